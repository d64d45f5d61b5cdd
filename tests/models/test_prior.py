import mujoco
import numpy as np

from dimctrl.envs import make_env
from dimctrl.models.prior import input_matrix_at, simulator_prior


def test_finite_differences_through_the_step_match_chained_mujoco_derivatives():
    """With the Euler integrator (mjd_transitionFD does not support the tasks' RK4), the
    input matrix of one control step equals MuJoCo's per-step B chained over frame_skip."""
    env = make_env("Hopper-v5", seed=0)
    u = env.unwrapped
    m, d = u.model, u.data
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    for _ in range(5):
        env.step(np.array([0.2, -0.1, 0.1], np.float32))
    state = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    a = np.array([0.3, 0.1, -0.2])
    ours = input_matrix_at(u, state, a, eps=1e-5)

    mujoco.mj_setState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d.ctrl[:] = a
    nx = 2 * m.nv + m.na
    chained = None
    for _ in range(u.frame_skip):
        A, B = np.zeros((nx, nx)), np.zeros((nx, m.nu))
        mujoco.mjd_transitionFD(m, d, 1e-6, True, A, B, None, None)
        chained = B if chained is None else A @ chained + B
        mujoco.mj_step(m, d)
    # Hopper's observation is qpos[1:] and qvel (rootx is left out).
    in_obs = np.concatenate([chained[1 : m.nv], chained[m.nv : 2 * m.nv]])
    np.testing.assert_allclose(ours, in_obs, atol=2e-4)


def test_simulator_prior_has_the_actuated_structure():
    L0 = simulator_prior("InvertedPendulum-v5", samples=4)
    assert L0.shape == (4, 1)
    # Pushing the cart accelerates it and tips the pole the other way.
    assert L0[2, 0] > 0 and L0[3, 0] < 0
