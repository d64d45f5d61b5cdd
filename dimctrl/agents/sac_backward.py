"""SAC's update with its backward pass written out by hand.

:meth:`dimctrl.agents.sac.SAC.losses` states the three SAC losses and lets autograd
differentiate them; that is the readable definition, and the tests hold this module to it
(the same gradients, to rounding). This module computes the same gradients directly,
which on a CPU is much faster: a SAC update is mostly small operations, and autograd adds
a node, a saved tensor and a dispatch per operation. Writing the backward pass out also
lets the update share work autograd cannot see:

* the actor runs **once** on ``[next_obs; obs]`` (2B rows): the next-state sample for
  the target and the reparameterised sample for the actor loss come from one forward pass;
* the online critics run **once** on ``[(obs, a); (obs, pi(obs))]``: the critic loss
  uses the first B rows, the actor's Q term the last B. In the backward pass the weight
  gradients take only the first B rows (the actor's Q term does not train the critics,
  as ``detach_params`` says in the autograd version) while the input gradients of the
  last B rows carry ``dQ/da`` to the actor;
* layers below the last need no input gradient where nothing upstream learns from it
  (the critic's first layer: only the action columns of the last B rows).

The maths, for a layer ``y = x W + b`` followed by a ReLU ``h = max(y, 0)``:
``dW = x^T dy``, ``db = sum_rows dy``, ``dx = dy W^T``, and ``dy = dh * [h > 0]``. For the
squashed Gaussian ``a = tanh(u)``, ``u = mu + sigma eps``, ``log sigma = m + r tanh(z)``
(``m``, ``r`` the midpoint and half-range of the log-std bounds) and
``log pi = sum(-eps^2 / 2 - log sigma - log sqrt(2 pi) - log(1 - a^2))``:
``d log pi / du = 2a``, ``d log pi / d log sigma = -1`` at fixed ``eps``,
``du / d log sigma = sigma eps``, ``da / du = 1 - a^2`` and
``d log sigma / dz = r (1 - tanh(z)^2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from dimctrl.networks import EnsembleLinear

if TYPE_CHECKING:
    from dimctrl.agents.sac import SAC
    from dimctrl.batch import Batch

_threshold_backward = torch.ops.aten.threshold_backward
_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def affine_layers(module: nn.Module) -> list[tuple[Tensor, Tensor]]:
    """``(weight, bias)`` of each affine layer of an MLP, in order (nn.Linear or EnsembleLinear)."""
    return [(m.weight, m.bias) for m in module.modules() if isinstance(m, nn.Linear | EnsembleLinear)]


@dataclass(frozen=True)
class Layers:
    """The affine layers of a SAC agent's three networks."""

    actor: list[tuple[Tensor, Tensor]]
    critic: list[tuple[Tensor, Tensor]]
    critic_target: list[tuple[Tensor, Tensor]]
    trained: list[Tensor] = field(init=False)
    """Actor's then critics' parameters, as SAC's optimiser holds them (the temperature last)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "trained", [p for wb in (*self.actor, *self.critic) for p in wb])


def _forward(x: Tensor, layers: list[tuple[Tensor, Tensor]]) -> list[Tensor]:
    """Inputs of every layer and the output: ``[x, h1, ..., hL, y]`` (ReLU between layers).

    2-d weights are ``nn.Linear``'s ``(out, in)`` on ``(rows, in)`` inputs; 3-d weights are
    an ensemble's ``(E, in, out)`` on ``(E, rows, in)`` inputs.
    """
    acts = [x]
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        if w.dim() == 2:
            x = torch.addmm(b, x, w.t())
        elif w.shape[-1] == 1:  # a dot product per row: several times faster than a skinny bmm
            x = torch.linalg.vecdot(x, w.transpose(1, 2)).unsqueeze(-1) + b
        else:
            x = torch.baddbmm(b, x, w)
        if i < last:
            x = x.relu_()
        acts.append(x)
    return acts


def _backward(
    grad: Tensor,
    acts: list[Tensor],
    layers: list[tuple[Tensor, Tensor]],
    rows: slice,
    input_grad_of: tuple[slice, slice] | None = None,
) -> tuple[list[Tensor], Tensor | None]:
    """Parameter gradients of an MLP from the gradient of its output.

    Parameters
    ----------
    grad : Tensor
        Gradient of the loss with respect to the output, over all the rows ``acts`` hold.
    acts : list of Tensor
        What :func:`_forward` returned.
    layers : list of (Tensor, Tensor)
        The layers' ``(weight, bias)``.
    rows : slice
        The rows whose gradient trains the parameters; the others only carry input gradients.
    input_grad_of : (slice, slice) or None
        Rows and columns of the input whose gradient is wanted, or None for none.

    Returns
    -------
    grads : list of Tensor
        ``[dW1, db1, ..., dWL, dbL]`` in the parameters' own layouts.
    input_grad : Tensor or None
        The gradient of the chosen input columns.
    """
    grads: list[Tensor] = []
    input_grad = None
    for i in range(len(layers) - 1, -1, -1):
        w, _ = layers[i]
        x, g = acts[i][..., rows, :], grad[..., rows, :]
        if w.dim() == 2:
            grads += [g.sum(0), torch.mm(g.t(), x)]
        elif w.shape[-1] == 1:  # outputs of width 1: products along rows instead of skinny bmms
            grads += [g.sum(1, keepdim=True), (x * g).sum(1, keepdim=True).transpose(1, 2)]
        else:
            grads += [g.sum(1, keepdim=True), torch.bmm(x.transpose(1, 2), g)]
        if i > 0:
            if w.dim() == 3 and w.shape[-1] == 1:
                back = grad * w.transpose(1, 2)
            else:
                back = grad @ (w if w.dim() == 2 else w.transpose(1, 2))
            grad = _threshold_backward(back, acts[i], 0)
        elif input_grad_of is not None:
            in_rows, in_cols = input_grad_of
            wt = w[:, in_cols] if w.dim() == 2 else w[:, in_cols].transpose(1, 2)
            input_grad = grad[..., in_rows, :] @ wt
    grads.reverse()  # built as [db_L, dW_L, ..., db_1, dW_1]
    return grads, input_grad


def update_gradients(agent: SAC, batch: Batch, noise: Tensor) -> dict[str, Tensor]:
    """Put the gradients of SAC's three losses into ``.grad`` of every parameter.

    The same gradients as ``sum(agent.losses(batch, noise)[0]).backward()``; see the
    module docstring. Returns the same metrics as :meth:`SAC.losses`.
    """
    cfg, E, B = agent.config, agent.seeds, batch.obs.shape[-2]
    m, n = agent.action_dim, agent.obs_dim
    actor_layers, critic_layers, target_layers = agent.layers.actor, agent.layers.critic, agent.layers.critic_target
    now, nxt = slice(B, None), slice(None, B)
    with torch.no_grad():
        log_alpha = agent.log_alpha.detach()
        alpha = log_alpha.exp()
        alpha_b = alpha if E == 1 else alpha.unsqueeze(-1)  # broadcasts against (E, B, m)

        # Actor, once on [next_obs; obs].
        acts = _forward(torch.cat([batch.next_obs, batch.obs], -2), actor_layers)
        mu, raw = acts[-1].chunk(2, -1)
        squash = torch.tanh(raw)
        log_std = torch.add(agent.actor.log_std_mid, squash, alpha=agent.actor.log_std_half)
        std = log_std.exp()
        eps = torch.cat([noise[0], noise[1]], -2)
        u = torch.addcmul(mu, std, eps)
        a = torch.tanh(u)
        logp = -0.5 * eps.square() - log_std - _HALF_LOG_2PI
        logp = (logp - 2.0 * (_LOG_2 - u - nn.functional.softplus(-2.0 * u))).sum(-1)

        # Target critics on the next states.
        z_next = torch.cat([batch.next_obs, a[..., nxt, :]], -1)
        q_next = _forward(_per_critic(z_next, E), target_layers)[-1].squeeze(-1)  # (2E, B)
        q_next = q_next.view(2, E, B) if E > 1 else q_next
        target = batch.reward + cfg.gamma * (1.0 - batch.terminated) * (q_next.min(0).values - alpha * logp[..., nxt])

        # Online critics, once on [(obs, a); (obs, pi(obs))].
        obs2 = torch.cat([batch.obs, batch.obs], -2)
        z = torch.cat([obs2, torch.cat([agent.normalize_action(batch.action), a[..., now, :]], -2)], -1)
        c_acts = _forward(_per_critic(z, E), critic_layers)
        q = c_acts[-1].squeeze(-1)  # (2E, 2B)
        q = q.view(2, E, 2 * B) if E > 1 else q
        diff = q[..., nxt] - target
        q_pi_min, chosen = q[..., now].min(0)
        logp_pi = logp[..., now]
        actor_on = agent.updates >= cfg.actor_delay

        dq_pi = torch.zeros_like(diff).scatter_(0, chosen.unsqueeze(0), -1.0 / B if actor_on else 0.0)
        dq = torch.cat([diff / B, dq_pi], -1).view(2 * E, 2 * B, 1)
        critic_grads, d_action = _backward(dq, c_acts, critic_layers, nxt, (now, slice(n, n + m)))
        assert d_action is not None
        d_action = d_action.view(2, *((E,) if E > 1 else ()), B, m).sum(0)  # both critics' dQ/da

        # Actor backward through the reparameterised sample of the last B rows.
        a_pi, std_pi, eps_pi, squash_pi = a[..., now, :], std[..., now, :], eps[..., now, :], squash[..., now, :]
        g_logp = alpha_b / B if actor_on else torch.zeros_like(alpha_b)
        du = torch.addcmul(d_action * (1.0 - a_pi.square()), a_pi, 2.0 * g_logp)
        d_log_std = du * std_pi * eps_pi - g_logp
        d_raw = d_log_std * (agent.actor.log_std_half * (1.0 - squash_pi.square()))
        acts_now = [h[..., now, :] for h in acts]
        actor_grads, _ = _backward(torch.cat([du, d_raw], -1), acts_now, actor_layers, slice(None))

        entropy_gap = logp_pi.mean(-1, keepdim=E > 1) + agent.target_entropy
        alpha_grad = -entropy_gap if actor_on else torch.zeros_like(entropy_gap)

        for p, g in zip(agent.layers.trained, [*actor_grads, *critic_grads], strict=True):
            p.grad = g
        agent.log_alpha.grad = alpha_grad.view(agent.log_alpha.shape)

        critic_loss = 0.5 * diff.square().mean(-1).sum()
        actor_loss = (alpha * logp_pi - q_pi_min).mean(-1)
        alpha_loss = -log_alpha * entropy_gap
        if E > 1:
            actor_loss, alpha_loss = actor_loss.sum(), alpha_loss.sum()
        return {
            "losses/critic": critic_loss,
            "losses/actor": actor_loss,
            "losses/alpha": alpha_loss,
            "charts/alpha": alpha if E == 1 else alpha.mean(),
            "charts/entropy": -logp_pi.mean(),
            "charts/q": q[..., nxt].mean(),
        }


def _per_critic(z: Tensor, seeds: int) -> Tensor:
    """Critic inputs ``(2E, rows, k)``: each seed's rows for its critic 1, then for its critic 2."""
    return z.expand(2, *z.shape).contiguous() if seeds == 1 else z.repeat(2, 1, 1)
