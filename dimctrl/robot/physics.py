"""A MuJoCo model's physical parameters as scales on their nominal values.

Each actuator's gear, each joint's damping, armature and friction loss (dry friction), each
body's mass (inertia follows) and the contacts' sliding friction: the quantities a motor, a
gearbox, a load, wear or a floor change.
:func:`parameters_of` lists those a model has, :class:`PhysicalModel` writes nominal values
times scales into a simulator's model (the predictor's, which
:class:`~dimctrl.estimators.physics_id.PhysicsIdentifier` identifies).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dimctrl.scenarios import JOINT_ARRAYS

QUANTITIES = ("actuator_gear", "joint_damping", "joint_armature", "joint_frictionloss", "body_mass", "geom_friction")
JOINT_QUANTITIES = JOINT_ARRAYS
"""The per-degree-of-freedom quantities and their ``MjModel`` arrays (a scenario's joint tables)."""


@dataclass(frozen=True)
class Parameter:
    """One identified scale: a quantity of some model elements."""

    name: str
    """``quantity[element]``, e.g. ``joint_damping[hinge]``."""
    quantity: str
    rows: tuple[int, ...]
    """Rows of the ``MjModel`` array it scales."""
    reference: tuple[float, ...] | None = None
    """An additive parameter (a quantity that is zero in the nominal model, which no scale can
    move): per row, the amount its scale ``s`` adds as ``reference * (s - 1)`` for ``s > 1``
    (nothing below). None: the nominal value times the scale."""


def parameters_of(
    model: mujoco.MjModel, quantities: tuple[str, ...], grouped: bool = False, additive: tuple[str, ...] = (),
    apart: tuple[str, ...] = (),
) -> list[Parameter]:  # fmt: skip
    """The scales a model has among ``quantities``: elements whose nominal value is not zero
    (a scale of zero changes nothing), and the masses of the bodies the actuators move whose
    doubling changes the joint-space inertia by at least 1% (Reacher's links weigh 36 g beside
    a reflected inertia that is nearly all of the arm's: their masses cannot be identified,
    and an estimate driven to its bound made the predictor stiff). For the quantities in
    ``additive`` (:data:`JOINT_QUANTITIES`), the hinge and slide joints where they are
    zero get an additive parameter (:attr:`Parameter.reference`): the joint's own inertia (the
    diagonal of the joint-space inertia at the reference pose) for armature, so that a scale of 2
    doubles it; that inertia per 100 physics steps for damping, so that a scale of 2 damps the
    joint alone with a time constant of 100 steps; a tenth of the peak force of the actuators
    driving the joint for friction loss (joints no actuator drives get none); only joints an
    actuator moves, itself or through the joint-space inertia (not Reacher's target). ``grouped``:
    one scale per quantity (the gears per actuator, and the quantities in ``apart`` per element;
    a quantity there with a ``+``, such as ``joint_armature+``, its additive parameters alone)."""
    out: list[Parameter] = []
    inertia = _joint_inertia(model, mujoco.MjData(model)) if additive else np.zeros((model.nv, model.nv))
    diagonal, moved = np.diag(inertia).copy(), _moved(model, inertia)
    peak = _peak_force(model) if "joint_frictionloss" in additive else np.zeros(model.nv)

    def name(obj: mujoco.mjtObj, i: int) -> str:
        return mujoco.mj_id2name(model, obj, i) or f"#{i}"

    if "actuator_gear" in quantities:
        for a in range(model.nu):
            if model.actuator_gear[a, 0] != 0:
                out.append(Parameter(f"actuator_gear[{name(mujoco.mjtObj.mjOBJ_ACTUATOR, a)}]", "actuator_gear", (a,)))
    for quantity, attr in JOINT_QUANTITIES.items():
        if quantity not in quantities:
            continue
        array = getattr(model, attr)
        for j in range(model.njnt):
            start = int(model.jnt_dofadr[j])
            width = {0: 6, 1: 3}.get(int(model.jnt_type[j]), 1)
            rows = tuple(range(start, start + width))
            if np.any(array[list(rows)] != 0):
                out.append(Parameter(f"{quantity}[{name(mujoco.mjtObj.mjOBJ_JOINT, j)}]", quantity, rows))
            elif quantity in additive and width == 1 and diagonal[start] > 0 and moved[start]:
                if quantity == "joint_frictionloss":
                    if peak[start] <= 0:
                        continue
                    per = 0.1 * peak[start]
                else:
                    per = diagonal[start] / (100 * model.opt.timestep if quantity == "joint_damping" else 1.0)
                label = f"{quantity}+[{name(mujoco.mjtObj.mjOBJ_JOINT, j)}]"
                out.append(Parameter(label, quantity, rows, (float(per),)))
    if "body_mass" in quantities:
        bodies = _massive(model)
        out += [Parameter(f"body_mass[{name(mujoco.mjtObj.mjOBJ_BODY, b)}]", "body_mass", (b,)) for b in bodies]
    if "geom_friction" in quantities and np.any(model.geom_contype | model.geom_conaffinity):
        out.append(Parameter("geom_friction[*]", "geom_friction", tuple(range(model.ngeom))))
    if grouped:  # one scale per quantity (the gears stay per actuator)
        merged: dict[str, Parameter] = {}
        for p in out:
            key = p.quantity + ("+" if p.reference is not None else "")  # additive ones in groups of their own
            if p.quantity == "actuator_gear" or p.quantity in apart or key in apart:
                merged[p.name] = p
            elif key in merged:
                q = merged[key]
                ref = None if p.reference is None else (*(q.reference or ()), *p.reference)
                merged[key] = Parameter(f"{key}[*]", p.quantity, q.rows + p.rows, ref)
            else:
                merged[key] = Parameter(f"{key}[*]", p.quantity, p.rows, p.reference)
        out = list(merged.values())
    return out


def drives_hinges(model: mujoco.MjModel) -> bool:
    """Whether every actuator of ``model`` turns a hinge joint itself (a robot arm's motors, as
    Reacher's; not a cart's slide joint, nor a tendon or a site)."""
    joint, hinge = int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtJoint.mjJNT_HINGE)
    return model.nu > 0 and all(
        int(model.actuator_trntype[a]) == joint and int(model.jnt_type[int(model.actuator_trnid[a, 0])]) == hinge
        for a in range(model.nu)
    )


def _joint_inertia(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The joint-space inertia matrix ``(nv, nv)`` at ``data``'s pose (the model's reference pose
    for a fresh ``MjData``)."""
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    try:
        mujoco.mj_fullM(model, data, M)
    except TypeError:  # MuJoCo before 3.3: (model, dst, qM)
        mujoco.mj_fullM(model, M, data.qM)
    return M


def _peak_force(model: mujoco.MjModel) -> np.ndarray:
    """Per degree of freedom, the sum of the peak forces of the joint actuators driving it
    (``|gear| * max |ctrlrange|``; 0 where none does, or where a control is unlimited)."""
    out = np.zeros(model.nv)
    for a in range(model.nu):
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT) or not model.actuator_ctrllimited[a]:
            continue
        dof = int(model.jnt_dofadr[int(model.actuator_trnid[a, 0])])
        out[dof] += abs(float(model.actuator_gear[a, 0])) * float(np.max(np.abs(model.actuator_ctrlrange[a])))
    return out


def _moved(model: mujoco.MjModel, inertia: np.ndarray) -> np.ndarray:
    """Per degree of freedom, whether an actuator moves it: a joint actuator drives it, or it
    shares joint-space inertia (``inertia``, at the reference pose) with one that is driven
    (every one where an actuator acts through a tendon or a site)."""
    driven = np.zeros(model.nv, bool)
    for a in range(model.nu):
        if int(model.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            return np.ones(model.nv, bool)
        driven[int(model.jnt_dofadr[int(model.actuator_trnid[a, 0])])] = True
    return driven | np.any(inertia[:, driven] != 0, axis=1)


def _massive(model: mujoco.MjModel, share: float = 0.01) -> list[int]:
    """Bodies of a kinematic tree with an actuated joint (not Reacher's target) whose doubled mass and
    inertia change the joint-space inertia matrix, restricted to those bodies' joints, by at
    least ``share`` of its largest diagonal entry (at the model's reference pose)."""
    actuated = {int(model.jnt_bodyid[model.actuator_trnid[a, 0]]) for a in range(model.nu)}
    root = [b for b in range(model.nbody)]
    for b in range(1, model.nbody):  # the body below the world that each body hangs from
        while int(model.body_parentid[root[b]]) > 0:
            root[b] = int(model.body_parentid[root[b]])
    driven = {root[b] for b in actuated}
    moved = [b for b in range(1, model.nbody) if root[b] in driven]
    dofs = [d for d in range(model.nv) if int(model.dof_bodyid[d]) in moved]
    data = mujoco.MjData(model)

    def inertia() -> np.ndarray:
        return _joint_inertia(model, data)[np.ix_(dofs, dofs)]

    base = inertia()
    scale = float(np.max(np.abs(np.diag(base)))) if dofs else 0.0
    keep = []
    for b in moved:
        mass, body_inertia = float(model.body_mass[b]), model.body_inertia[b].copy()
        model.body_mass[b], model.body_inertia[b] = 2 * mass, 2 * body_inertia
        changed = float(np.max(np.abs(inertia() - base)))
        model.body_mass[b], model.body_inertia[b] = mass, body_inertia
        if mass > 0 and changed >= share * scale:
            keep.append(b)
    return keep


def _index(rows: np.ndarray) -> slice | np.ndarray:
    """``rows`` as a slice where they are consecutive (a slice's write costs less than an
    index array's; the entries written are the same)."""
    if rows.size and np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size)):
        return slice(int(rows[0]), int(rows[0]) + int(rows.size))
    return rows


class PhysicalModel:
    """Sets a simulator model's parameters to nominal times per-parameter scales.

    The parameters' entries of the model are this object's to write: it skips a parameter
    whose scale has not moved since it last wrote it, so a value written there by anything
    else stays until that scale moves."""

    def __init__(self, model: mujoco.MjModel, parameters: list[Parameter]) -> None:
        self.model, self.parameters = model, parameters
        self._nominal = {
            "actuator_gear": model.actuator_gear[:, 0].copy(),
            **{q: getattr(model, attr).copy() for q, attr in JOINT_QUANTITIES.items()},
            "body_mass": model.body_mass.copy(),
            "body_inertia": model.body_inertia.copy(),
            "geom_friction": model.geom_friction[:, 0].copy(),
        }
        arrays = {"actuator_gear": model.actuator_gear[:, 0], "body_mass": model.body_mass,
                  "geom_friction": model.geom_friction[:, 0],
                  **{q: getattr(model, attr) for q, attr in JOINT_QUANTITIES.items()}}  # fmt: skip
        self._writes: list[tuple[np.ndarray, np.ndarray, slice | np.ndarray, np.ndarray | None, np.ndarray | None]] = []
        self._additive: list[np.ndarray | None] = []
        for p in parameters:
            rows = np.array(p.rows)
            inertia = p.quantity == "body_mass"
            self._writes.append((
                arrays[p.quantity], self._nominal[p.quantity][rows], _index(rows),
                model.body_inertia if inertia else None, self._nominal["body_inertia"][rows] if inertia else None,
            ))  # fmt: skip
            self._additive.append(None if p.reference is None else np.asarray(p.reference, float))
        self._written = np.full(len(parameters), np.nan)  # the scale each parameter was last written at (none yet)

    def apply(self, scales: np.ndarray) -> None:
        """Nominal values times ``scales`` (one per parameter; 1 everywhere is the nominal robot).

        Only the parameters' own entries are written, and only those whose scale differs from
        the one this wrote last (the identification's finite differences call this once per
        parameter and step, each probe moving one scale: one comparison of the vectors finds
        it). Body inertia scales with mass. ``mj_setConst`` is not run: the quantities it
        derives (subtree masses, solver scalings) do not enter the smooth dynamics of a step.
        """
        scales = np.asarray(scales, float)
        if scales.shape != self._written.shape:
            raise ValueError(f"apply takes {len(self._written)} scales, got shape {scales.shape}")
        moved = np.flatnonzero(scales != self._written)  # NaN (never written) differs from all
        if moved.size == 0:
            return
        self._written[moved] = scales[moved]
        for k in moved.tolist():
            target, nominal, rows, twin, twin_nominal = self._writes[k]
            added, scale = self._additive[k], float(scales[k])
            if added is not None:  # zero in the nominal model: an amount added above scale 1
                target[rows] = nominal + added * max(scale - 1.0, 0.0)
                continue
            target[rows] = nominal * scale
            if twin is not None and twin_nominal is not None:
                twin[rows] = twin_nominal * scale
