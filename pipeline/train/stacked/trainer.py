"""K TD3+BC runs updated together: d3rlpy's ``TD3PlusBCImpl.inner_update``, stacked over runs.

One :meth:`StackedTD3PlusBC.update` is, for every run k at once, what
``algo.update(batch_k)`` does in d3rlpy 2.8 (TD3+BC, Fujimoto & Gu 2021;
TD3, Fujimoto et al. 2018), in the same order and with the same
train/eval modes:

1. critic (all four networks in train mode: batch norm on batch statistics,
   updating the running ones, dropout on):
   ``a' = clip(pi_targ(s') + clip(sigma * N(0, 1), -c, c), -1, 1)``,
   ``y = r + gamma * min_j Q_targ_j(s', a') * (1 - done)``,
   ``L_Q = sum_j mean (Q_j(s, a) - y)^2``; Adam step;
2. every ``update_actor_interval`` steps (counted from 0), actor with the
   critics in eval mode: ``lambda_k = alpha_k / mean|Q_1(s, pi(s))|``
   (detached), ``L_pi = -lambda_k mean Q_1(s, pi(s)) + mean (pi(s) - a)^2``;
   Adam step; then soft target updates ``theta' <- (1 - tau) theta' + tau theta``
   of the critics, then of the actor (parameters only: the target networks'
   batch-norm running statistics are their own, as in d3rlpy).

Runs never mix: each has its own parameters, batch-norm statistics, Adam
moments (Adam is elementwise, so one optimiser over the stacked tensors is K
optimisers), alpha, and its own ``torch.Generator`` for dropout masks and
target-smoothing noise, drawn in d3rlpy's order (target actor's masks, the
noise, each target critic's masks, each critic's masks, the actor's masks).
Observations are standardised with each run's own statistics and actions
min-max scaled to [-1, 1] from the workspace bounds, with the expressions of
d3rlpy's ``StandardObservationScaler`` / ``MinMaxActionScaler``.

Numerics. fp32 uses, per run, the kernels d3rlpy's modules reach (see
:mod:`pipeline.train.stacked.nets`), a foreach Adam (the for-loop Adam's bits) and
d3rlpy's random draws, so a run's weights equal d3rlpy's bit for bit, in a
group of any size. bf16 autocasts the matmuls and keeps activations in
bf16, and takes a fused Adam and cheaper dropout draws (:meth:`_masks`):
~2x the fp32 throughput of a 9-run group on an AMX CPU, not bit-equal to
anything but itself. A bf16 run still equals itself trained alone or in a
group of any size (tests/test_stacked.py), where no kernel's path depends
on K: the fused Adam only on tensors whose per-run blocks are whole vector
units (:func:`adam_groups`); hidden units a multiple of 32 (batch norm's
bf16 vectors); and every product of one member above 16^3 multiply-adds
(PyTorch sends smaller bf16 products to another kernel, and a stacked
product's size grows with K). The paper's network (256 units, batch 256)
meets all three; a tiny test network (16 units, batch 32) does not.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import numpy as np
import torch
from d3rlpy.dataset import TransitionMiniBatch

from pipeline.core.mdp import ACTION_DIM, OBS_DIM
from pipeline.core.workspace import Workspace
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.stacked.nets import StackedD2RL, relu_bn_dropout
from pipeline.train.stacked.options import StackedConfig, resolve_device, resolve_precision

OBS_EPS = 1e-3  # d3rlpy StandardObservationScaler.eps
LOSS_NAMES = ("critic_loss", "actor_loss", "bc_loss")


class StackedTD3PlusBC:
    """The four networks and two optimisers of K TD3+BC runs, stacked (see the module docstring)."""

    def __init__(
        self,
        cfg: TD3PlusBCHyperparams,
        alphas: Sequence[float],
        obs_mean: np.ndarray,
        obs_std: np.ndarray,
        workspace: Workspace,
        options: StackedConfig | None = None,
    ):
        options = options or StackedConfig()
        self.cfg, self.options = cfg, options
        self.n_runs = k = len(alphas)
        self.device = resolve_device(options)
        self.precision = resolve_precision(options)
        self.compute_dtype = torch.bfloat16 if self.precision == "bf16" else torch.float32
        obs_mean, obs_std = np.asarray(obs_mean, dtype=np.float64), np.asarray(obs_std, dtype=np.float64)
        if obs_mean.shape != (k, OBS_DIM) or obs_std.shape != (k, OBS_DIM):
            raise ValueError(f"obs_mean/obs_std must be ({k}, {OBS_DIM}), got {obs_mean.shape} / {obs_std.shape}")
        self.obs_mean, self.obs_std = obs_mean, obs_std  # float64, as make_algo takes them
        dev = self.device
        # The scalers' torch constants, cast to float32 as d3rlpy's _set_torch_value does.
        self._mean = torch.tensor(obs_mean, dtype=torch.float32, device=dev).unsqueeze(1)
        self._std = torch.tensor(obs_std, dtype=torch.float32, device=dev).unsqueeze(1)
        lo, hi = workspace.action_bounds()
        self._act_min = torch.tensor(lo, dtype=torch.float32, device=dev)
        self._act_max = torch.tensor(hi, dtype=torch.float32, device=dev)
        self.alphas = tuple(float(a) for a in alphas)
        self._alpha = torch.tensor(self.alphas, dtype=torch.float32, device=dev)

        def net(members: int, in_size: int, out_size: int) -> StackedD2RL:
            return StackedD2RL(k, members, in_size, out_size, cfg.hidden_units, cfg.n_layers, cfg.batch_norm, cfg.dropout).to(dev)

        self.policy = net(1, OBS_DIM, ACTION_DIM)
        self.targ_policy = net(1, OBS_DIM, ACTION_DIM)
        self.critics = net(cfg.n_critics, OBS_DIM + ACTION_DIM, 1)
        self.targ_critics = net(cfg.n_critics, OBS_DIM + ACTION_DIM, 1)
        for p in (*self.targ_policy.parameters(), *self.targ_critics.parameters()):
            p.requires_grad_(False)
        # foreach: the same bits as d3rlpy's default (for-loop) Adam, 1.5x faster here; fused: one pass over
        # the moments, 2.8x faster, 1e-7 apart, so only where bf16 has given up bit equality anyway.
        fast = self.precision == "bf16"
        betas = (cfg.adam_betas[0], cfg.adam_betas[1])
        self.actor_optim = torch.optim.Adam(
            adam_groups(self.policy, fast), lr=cfg.actor_learning_rate, betas=betas, eps=cfg.adam_eps
        )
        self.critic_optim = torch.optim.Adam(
            adam_groups(self.critics, fast), lr=cfg.critic_learning_rate, betas=betas, eps=cfg.adam_eps
        )
        self.generators = [torch.Generator(device=dev) for _ in range(k)]
        self._half_rows = half_dropout_rows(dev)
        self.grad_step = 0
        if options.compile and cfg.batch_norm:
            # Only the elementwise blocks: compiling the whole losses was 4x slower (inductor's CPU
            # matmuls do not reach AMX); see benchmarks/train_speed_stacked.py for the figures.
            block = torch.compile(relu_bn_dropout, dynamic=False)
            for m in (self.policy, self.targ_policy, self.critics, self.targ_critics):
                m.fused_block = block

    def _autocast(self) -> AbstractContextManager[Any]:
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def scale_observations(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self._mean) / (self._std + OBS_EPS)

    def scale_actions(self, act: torch.Tensor) -> torch.Tensor:
        return ((act - self._act_min) / (self._act_max - self._act_min)) * 2.0 - 1.0

    def unscale_actions(self, act: torch.Tensor) -> torch.Tensor:
        return ((self._act_max - self._act_min) * ((act + 1.0) / 2.0)) + self._act_min

    def stack_batches(self, batches: Sequence[TransitionMiniBatch]) -> dict[str, torch.Tensor]:
        """One mini-batch per run -> (K, B, ...) tensors on the device, scaled as d3rlpy's TorchMiniBatch."""
        if len(batches) != self.n_runs:
            raise ValueError(f"expected {self.n_runs} mini-batches (one per run), got {len(batches)}")

        def stacked(name: str) -> torch.Tensor:
            arr = np.stack([np.asarray(getattr(b, name), dtype=np.float32) for b in batches])
            return torch.from_numpy(arr).to(self.device)

        return {
            "observations": self.scale_observations(stacked("observations")),
            "actions": self.scale_actions(stacked("actions")),
            "rewards": stacked("rewards"),
            "next_observations": self.scale_observations(stacked("next_observations")),
            "terminals": stacked("terminals"),
            "intervals": stacked("intervals"),
        }

    def _draw(self, shape: tuple[int, ...], normal: bool = False) -> torch.Tensor:
        """(K, *shape): run k's slice from run k's generator (uniform_/normal_ are what rand_like/randn call)."""
        out = torch.empty((self.n_runs, *shape), device=self.device)
        for k, gen in enumerate(self.generators):
            if normal:
                out[k].normal_(generator=gen)
            else:
                out[k].uniform_(generator=gen)
        return out

    def _masks(self, members: int, batch: int) -> torch.Tensor | None:
        """(K * members, n_layers, B, H) dropout multipliers 0 or 1/(1-p), in the compute dtype.

        fp32: as pipeline.train.networks.Dropout draws them (``rand >= p``, one
        float per unit), so the stream is d3rlpy's. bf16: from 16-bit
        uniforms (8-bit when 256 p is an integer; p otherwise rounded to a
        multiple of 2^-16) cut from 64-bit draws of the same generator, and
        for the paper's p = 0.5 from one random bit per unit, each byte
        turned into 8 multipliers by one table lookup: the float draws cost
        ~3 ns per unit and their masks a third of a bf16 step of 9 runs; the
        16-bit sign-bit masks ~1 ns; the one-bit ones 0.25 ns.
        """
        p = self.cfg.dropout
        if not p:
            return None
        shape = (members, self.cfg.n_layers, batch, self.cfg.hidden_units)
        scale = 1.0 / (1.0 - p)
        if self.precision == "bf16" and p == 0.5:
            # Each uniform bit keeps with probability 1/2: a byte of 8 bits indexes the row of 8
            # bf16 multipliers (0 or 2.0, as int16 bit patterns) it stands for.
            n = int(np.prod(shape))
            n_bytes = -(-n // 8)
            rows = self._draw_bits((n_bytes,), 8).reshape(-1).to(torch.int32)
            mask = torch.index_select(self._half_rows, 0, rows).view(self.n_runs, n_bytes * 8)
            mask = mask[:, :n].reshape(self.n_runs, *shape).view(torch.bfloat16)
        elif self.precision == "bf16":
            bits = 8 if float(p * 256).is_integer() else 16
            # uint8 in [0, 2^8) or int16 in [-2^15, 2^15): P(keep) = 1 - p either way.
            keep = self._draw_bits(shape, bits) >= round(p * 2**bits) - (0 if bits == 8 else 2**15)
            mask = keep.to(self.compute_dtype).mul_(scale)
        else:
            # In place: 1.0 where u >= p, scaled. x * keep * s == x * (keep * s), keep being 0 or 1.
            mask = self._draw(shape).ge_(p).mul_(scale)
        return mask.view(self.n_runs * members, *shape[1:])

    def _draw_bits(self, shape: tuple[int, ...], bits: int) -> torch.Tensor:
        """(K, *shape) uniform ``bits``-bit integers from each run's generator: uint8, or int16 (signed)."""
        n = int(np.prod(shape))
        per_word = 64 // bits
        words = torch.empty((self.n_runs, -(-n // per_word)), dtype=torch.int64, device=self.device)
        for k, gen in enumerate(self.generators):
            words[k].random_(-(2**63), 2**63 - 1, generator=gen)
        return words.view(torch.uint8 if bits == 8 else torch.int16)[:, :n].reshape(self.n_runs, *shape)

    def _critic_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        # (K, B, 84) -> (K * C, B, 84): every critic of run k sees run k's [s, a].
        xa = torch.cat([obs, act], dim=2).to(self.compute_dtype)
        k, b, d = xa.shape
        return xa.unsqueeze(1).expand(k, self.cfg.n_critics, b, d).reshape(k * self.cfg.n_critics, b, d)

    def _critic_losses(
        self,
        batch: dict[str, torch.Tensor],
        targ_pi_masks: torch.Tensor | None,
        noise: torch.Tensor,
        targ_q_masks: torch.Tensor | None,
        q_masks: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(sum over runs of L_Q, per-run L_Q (K,))."""
        cfg, k, c = self.cfg, self.n_runs, self.cfg.n_critics
        next_obs = batch["next_observations"]
        with torch.no_grad(), self._autocast():
            mu = self.targ_policy(next_obs.to(self.compute_dtype), targ_pi_masks)
            clipped = (cfg.target_smoothing_sigma * noise).clamp(-cfg.target_smoothing_clip, cfg.target_smoothing_clip)
            action = (torch.tanh(mu) + clipped).clamp(-1.0, 1.0)
            q_next = self.targ_critics(self._critic_input(next_obs, action), targ_q_masks)
            target = q_next.view(k, c, *q_next.shape[1:]).min(dim=1).values
            gamma = cfg.gamma ** batch["intervals"]
            y = batch["rewards"] + gamma * target * (1 - batch["terminals"])
        with self._autocast():
            q = self.critics(self._critic_input(batch["observations"], batch["actions"]), q_masks)
        # F.mse_loss(reduction="none") then mean per critic, summed over critics, per run.
        squared = (q.view(k, c, *q.shape[1:]) - y.unsqueeze(1)) ** 2
        per_critic = run_means(squared.view(k * c, *q.shape[1:])).view(k, c)
        per_run = per_critic[:, 0]
        for j in range(1, c):
            per_run = per_run + per_critic[:, j]
        return per_run.sum(), per_run

    def _actor_losses(self, batch: dict[str, torch.Tensor], pi_masks: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(sum over runs of L_pi, per-run (actor_loss, bc_loss) (K, 2))."""
        with self._autocast():
            obs = batch["observations"]
            squashed = torch.tanh(self.policy(obs.to(self.compute_dtype), pi_masks))
            # The first critic, eval mode, weights detached: its gradient is discarded by d3rlpy too.
            q = self.critics(torch.cat([obs, squashed], dim=2).to(self.compute_dtype), member=0, detach=True)
        lam = run_means(q.abs()).detach().reciprocal() * self._alpha  # alpha / mean|Q|, as d3rlpy computes it
        bc = run_means((batch["actions"] - squashed) ** 2)
        actor = lam * -run_means(q) + bc
        return actor.sum(), torch.stack([actor, bc], dim=1)

    def _set_train(self) -> None:
        for m in (self.policy, self.targ_policy, self.critics, self.targ_critics):
            m.train()

    def update(self, batches: Sequence[TransitionMiniBatch]) -> torch.Tensor:
        """One gradient step of every run; (K, 3) losses (critic, actor, bc; NaN where the actor did not update)."""
        cfg, k = self.cfg, self.n_runs
        batch = self.stack_batches(batches)
        b = batch["observations"].shape[1]
        self._set_train()
        # Every run's draws in d3rlpy's order, each from its own generator.
        targ_pi_masks = self._masks(1, b)
        noise = self._draw((b, ACTION_DIM), normal=True)
        targ_q_masks = self._masks(cfg.n_critics, b)
        q_masks = self._masks(cfg.n_critics, b)

        self.critic_optim.zero_grad(set_to_none=False)
        critic_total, critic_loss = self._critic_losses(batch, targ_pi_masks, noise, targ_q_masks, q_masks)
        critic_total.backward()
        self.critic_optim.step()
        losses = torch.full((k, 3), float("nan"), device=self.device)
        losses[:, 0] = critic_loss.detach()

        if self.grad_step % cfg.update_actor_interval == 0:
            self.critics.eval()  # "Q function should be inference mode for stability" (d3rlpy)
            pi_masks = self._masks(1, b)
            self.actor_optim.zero_grad(set_to_none=False)
            actor_total, actor_losses = self._actor_losses(batch, pi_masks)
            actor_total.backward()
            self.actor_optim.step()
            losses[:, 1:] = actor_losses.detach()
            soft_update(self.targ_critics, self.critics, cfg.tau)
            soft_update(self.targ_policy, self.policy, cfg.tau)
        self.grad_step += 1
        return losses

    @torch.no_grad()
    def greedy_actions(self, observations: np.ndarray) -> np.ndarray:
        """(K, N, 78) raw observations (run k's in row k) -> (K, N, 6) desired poses: run k's deterministic policy."""
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
        self.policy.eval()
        with self._autocast():
            mu = self.policy(self.scale_observations(obs).to(self.compute_dtype))
        return self.unscale_actions(torch.tanh(mu)).cpu().numpy()

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed group needs, as tensors and plain values (``torch.load(weights_only=True)``)."""
        return {
            "policy": self.policy.state_dict(),
            "targ_policy": self.targ_policy.state_dict(),
            "critics": self.critics.state_dict(),
            "targ_critics": self.targ_critics.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "generators": [g.get_state() for g in self.generators],
            "grad_step": self.grad_step,
        }

    def run_state(self, runs: Sequence[int]) -> dict[str, Any]:
        """:meth:`state_dict` of runs ``runs`` only, in that order: what a group of just those runs, built
        with their specs, loads (:meth:`load_state_dict`) to go on exactly as they would have here.

        Every stacked tensor (weights, batch-norm statistics, Adam moments) keeps the rows of those runs'
        members; what all runs share (the step counters, ``bn_batches``) is kept as it is.
        """
        if not runs or any(not 0 <= r < self.n_runs for r in runs):
            raise ValueError(f"runs {list(runs)} are not a non-empty subset of this group's {self.n_runs}")
        state = self.state_dict()

        def rows(members: int) -> torch.Tensor:
            return torch.tensor([r * members + m for r in runs for m in range(members)], device=self.device)

        def pick(t: torch.Tensor, members: int) -> torch.Tensor:
            return t if t.dim() == 0 else t.index_select(0, rows(members)).clone()

        for name in ("policy", "targ_policy", "critics", "targ_critics"):
            members = getattr(self, name).n_members
            state[name] = {key: pick(t, members) for key, t in state[name].items()}
        for name, members in (("actor_optim", 1), ("critic_optim", self.cfg.n_critics)):
            optim = state[name]
            optim["state"] = {
                i: {key: pick(t, members) if isinstance(t, torch.Tensor) else t for key, t in s.items()}
                for i, s in optim["state"].items()
            }
        state["generators"] = [state["generators"][r] for r in runs]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("policy", "targ_policy", "critics", "targ_critics"):
            getattr(self, name).load_state_dict(state[name])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        if len(state["generators"]) != self.n_runs:
            raise ValueError(f"checkpoint holds {len(state['generators'])} runs' generators, the group has {self.n_runs}")
        for g, s in zip(self.generators, state["generators"], strict=True):
            g.set_state(s.cpu())  # generator states are CPU byte tensors, for CUDA generators too
        self.grad_step = int(state["grad_step"])


FUSED_ALIGN = 64  # floats: a multiple of every SIMD width and of the fused Adam's 16-float task unit


def adam_groups(module: StackedD2RL, fused: bool) -> list[dict[str, Any]]:
    """``module``'s parameters as Adam parameter groups, in their order (so the state's indices are the
    parameters' own): foreach everywhere, or, with ``fused``, the fused kernel wherever a member's block
    is a multiple of :data:`FUSED_ALIGN` floats.

    Why not fused everywhere: the fused CPU kernel runs a vector loop over 16-float units and a scalar
    tail, which round differently, and a (K, 6) head bias puts some runs' elements in the tail and others
    not, depending on K. With every member's block aligned, each element takes the vector path whatever
    the group, so a run comes out bit-identical alone or in a group of any size (tests/test_stacked.py);
    the unaligned tensors (the heads' biases, a few floats per run) take the foreach kernels.
    """
    groups: list[dict[str, Any]] = []
    for param in module.parameters():
        fast = fused and param[0].numel() % FUSED_ALIGN == 0
        if groups and groups[-1]["fused"] == fast:
            groups[-1]["params"].append(param)
        else:
            groups.append({"params": [param], "fused": fast, "foreach": not fast})
    return groups


def run_means(x: torch.Tensor) -> torch.Tensor:
    """(K, ...) -> (K,): each run's full mean, one reduction per run, as d3rlpy's ``.mean()`` of that run's
    tensor. One ``mean(dim=(1, 2))`` over the stack sums in an order that depends on K on some CPUs (measured
    on an AMD Zen 4: a run's actor loss 1 ulp apart in groups of 1 and 2), and a run must not depend on K."""
    return torch.stack([x[k].mean() for k in range(x.shape[0])])


def half_dropout_rows(device: torch.device) -> torch.Tensor:
    """(256, 8) int16: row v holds bf16 2.0's bit pattern where bit j of v is set, else 0 (p = 0.5 multipliers)."""
    two = int(torch.tensor(2.0, dtype=torch.bfloat16).view(torch.int16))
    bits = (torch.arange(256).unsqueeze(1) >> torch.arange(8)) & 1
    return (bits * two).to(torch.int16).to(device)


def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """d3rlpy's soft_sync: parameters only, in place."""
    with torch.no_grad():
        targets: list[torch.Tensor] = list(target.parameters())
        sources: list[torch.Tensor] = list(source.parameters())
        if len(targets) != len(sources):
            raise ValueError("target and source networks differ")
        # The loop's two ops, elementwise, over all tensors at once.
        torch._foreach_mul_(targets, 1 - tau)
        torch._foreach_add_(targets, list(torch._foreach_mul(sources, tau)))
