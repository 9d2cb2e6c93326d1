"""Episode replay buffer with TD-MPC2's slice sampling (facts §3, "Batch").

An episode of L <= ell steps is stored as L+1 entries (padded to ell+1): entry 0 holds the reset
observation, entry t holds (o_t, a_{t-1}, r_{t-1}). A sample is ``batch_size`` slices of H+1
consecutive entries, each inside one episode, returned as obs (H+1, B, O), action (H, B, A),
reward (H, B, 1), terminated (H, B, 1).

While every stored episode has the full ell steps (DMC) a slice is an episode drawn uniformly and
a start drawn uniformly in [0, ell - H]. Once episodes end early (a termination) the episode is
drawn uniformly among those with at least H steps and the start uniformly in [0, L - H], as
TorchRL's ``SliceSampler`` (TD-MPC2's) does, so a slice never crosses an episode's end.
"""

from __future__ import annotations

import torch


class EpisodeBuffer:
    """Fixed-capacity FIFO of complete episodes of at most ``episode_length`` steps each."""

    def __init__(
        self,
        capacity_steps: int,
        obs_dim: int,
        action_dim: int,
        episode_length: int,
        device: torch.device | str = "cpu",
    ):
        if capacity_steps < episode_length:
            raise ValueError(
                f"buffer capacity {capacity_steps} is below one episode ({episode_length} steps)"
            )
        self.episode_length = episode_length
        self.max_episodes = capacity_steps // episode_length
        self.device = torch.device(device)
        ell = episode_length
        # storage grows (doubling) up to max_episodes, so a large capacity costs nothing up front
        self.obs = torch.zeros(0, ell + 1, obs_dim, device=self.device)
        self.action = torch.zeros(0, ell, action_dim, device=self.device)
        self.reward = torch.zeros(0, ell, device=self.device)
        self.terminated = torch.zeros(0, ell, device=self.device)
        self.length = torch.zeros(0, dtype=torch.long)  # steps of each stored episode (CPU)
        self.num_added = 0  # episodes ever added

    def _reserve(self, n: int) -> None:
        have = self.obs.shape[0]
        if n <= have:
            return
        new = min(max(n, 2 * have, 8), self.max_episodes)
        for name in ("obs", "action", "reward", "terminated"):
            old = getattr(self, name)
            grown = torch.zeros(new, *old.shape[1:], device=self.device, dtype=old.dtype)
            grown[:have] = old
            setattr(self, name, grown)
        grown = torch.zeros(new, dtype=torch.long)
        grown[:have] = self.length
        self.length = grown

    def __len__(self) -> int:
        """Number of stored episodes."""
        return min(self.num_added, self.max_episodes)

    @property
    def num_transitions(self) -> int:
        return int(self.length[: len(self)].sum())

    def add(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        terminated: torch.Tensor | None = None,
    ) -> None:
        """Add one episode of L <= ell steps: obs (L+1, O), action (L, A), reward (L,) and
        optionally terminated (L,) (1 at a termination; None: all 0)."""
        ell = self.episode_length
        n = action.shape[0]
        if not 1 <= n <= ell or obs.shape[0] != n + 1 or reward.shape[0] != n:
            raise ValueError(
                f"episode must have L+1 observations and L actions/rewards with 1 <= L <= {ell}, "
                f"got {obs.shape[0]}, {action.shape[0]}, {reward.shape[0]}"
            )
        if terminated is not None and terminated.numel() != n:
            raise ValueError(f"terminated must have {n} entries, got {terminated.numel()}")
        i = self.num_added % self.max_episodes
        self._reserve(i + 1)
        if n < ell:  # clear a longer episode this slot held before
            for name in ("obs", "action", "reward", "terminated"):
                getattr(self, name)[i].zero_()
        self.obs[i, : n + 1] = obs.to(self.device)
        self.action[i, :n] = action.to(self.device)
        self.reward[i, :n] = reward.reshape(n).to(self.device)
        self.terminated[i, :n] = 0 if terminated is None else terminated.reshape(n).to(self.device)
        self.length[i] = n
        self.num_added += 1

    def sample(
        self, batch_size: int, horizon: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Uniform slices of horizon+1 entries, each inside one episode (module docstring)."""
        if len(self) == 0:
            raise RuntimeError("cannot sample from an empty buffer")
        ell = self.episode_length
        lengths = self.length[: len(self)]
        if bool((lengths == ell).all()):  # complete episodes only (DMC): the fixed-length draw
            ep = torch.randint(0, len(self), (batch_size,), generator=generator)
            start = torch.randint(0, ell - horizon + 1, (batch_size,), generator=generator)
        else:
            ok = torch.nonzero(lengths >= horizon).squeeze(1)
            if ok.numel() == 0:
                raise RuntimeError(
                    f"no stored episode has the {horizon} steps a slice of horizon {horizon} "
                    f"needs (the longest has {int(lengths.max())})"
                )
            ep = ok[torch.randint(0, ok.numel(), (batch_size,), generator=generator)]
            starts = (lengths[ep] - horizon + 1).double()
            start = torch.rand(batch_size, generator=generator, dtype=torch.float64) * starts
            start = start.long()
        ep, start = ep.to(self.device), start.to(self.device)
        steps = start.unsqueeze(0) + torch.arange(horizon + 1, device=self.device).unsqueeze(1)
        obs = self.obs[ep.unsqueeze(0), steps]  # (H+1, B, O)
        tsteps = steps[:-1]  # action/reward entry t+1 is stored at index t
        action = self.action[ep.unsqueeze(0), tsteps]
        reward = self.reward[ep.unsqueeze(0), tsteps].unsqueeze(-1)
        terminated = self.terminated[ep.unsqueeze(0), tsteps].unsqueeze(-1)
        return obs, action, reward, terminated

    def state_dict(self) -> dict:
        n = len(self)
        return {
            "episode_length": self.episode_length,
            "max_episodes": self.max_episodes,
            "num_added": self.num_added,
            "obs": self.obs[:n].cpu(),
            "action": self.action[:n].cpu(),
            "reward": self.reward[:n].cpu(),
            "terminated": self.terminated[:n].cpu(),
            "length": self.length[:n].clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        if (
            state["episode_length"] != self.episode_length
            or state["max_episodes"] != self.max_episodes
        ):
            raise ValueError(
                "buffer state does not fit this buffer: "
                f"episode_length {state['episode_length']} vs {self.episode_length}, "
                f"max_episodes {state['max_episodes']} vs {self.max_episodes}"
            )
        n = state["obs"].shape[0]
        self._reserve(n)
        self.obs[:n] = state["obs"].to(self.device)
        self.action[:n] = state["action"].to(self.device)
        self.reward[:n] = state["reward"].to(self.device)
        self.terminated[:n] = state["terminated"].to(self.device)
        # states saved before episodes could end early hold complete episodes only
        self.length[:n] = state.get("length", torch.full((n,), self.episode_length))
        self.num_added = int(state["num_added"])
