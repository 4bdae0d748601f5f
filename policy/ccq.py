"""Condition-Constrained Q-learning (CCQ, paper §III-C), pure logic: the state features (the paper's and bjot's
``relative`` set), the reward (eq. 6), `CCQNet` (3 x 256 -> 8) and its numpy forward pass, masked action selection
and TD target (eqs. 8, 9), `CCQLearner`, and the checkpoint format (the only I/O, at the bottom). Tensor names and
order are fixed by `TENSOR_NAMES`; the input width tells the feature set. Details: docs/ccq.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from common.errors import ConfigError
from common.world import FULL_ENERGY

N_ACTIONS = 8
HIDDEN = 256
#: Fixed tensor names, in the order they are flattened, uploaded and saved.
TENSOR_NAMES: tuple[str, ...] = (
    "fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias", "fc3.weight", "fc3.bias", "out.weight", "out.bias",
)
FEATURE_SETS = ("paper", "relative")
#: position (2), battery, target (2), 8 obstacle bits.
PAPER_DIM = 13
#: relative target (dx, dy scaled; unit direction; distance), d_0, battery, 8 obstacle bits.
RELATIVE_DIM = 15
#: Cells over which the relative offsets saturate: keeps inputs in [-1, 1] on any map size.
REL_SCALE = 32.0
ARRIVAL_REWARD = 100.0



# --------------------------------------------------------------------------- features and reward


def feature_dim(features: str) -> int:
    """Input width of a feature set."""
    if features == "paper":
        return PAPER_DIM
    if features == "relative":
        return RELATIVE_DIM
    raise ConfigError(f"unknown CCQ feature set {features!r}; expected one of {', '.join(FEATURE_SETS)}")


def features_for_dim(dim: int) -> str:
    """The feature set a network's input width belongs to."""
    for name in FEATURE_SETS:
        if feature_dim(name) == dim:
            return name
    raise ConfigError(f"a CCQ network with input width {dim} matches no feature set ({PAPER_DIM} or {RELATIVE_DIM})")


def paper_features(pos: np.ndarray, goal: np.ndarray, battery: np.ndarray, bits: np.ndarray,
                   size: np.ndarray) -> np.ndarray:
    """The paper's state, batched: (x, y, battery, x_t, y_t, 8 bits), positions divided by the map side - 1.

    pos, goal, size: (N, 2) as (x, y) / (width, height); battery: (N,); bits: (N, 8). Returns (N, 13) float32.
    """
    scale = np.maximum(np.asarray(size, dtype=np.float32) - 1.0, 1.0)
    out = np.empty((len(pos), PAPER_DIM), dtype=np.float32)
    out[:, 0:2] = pos / scale
    out[:, 2] = np.asarray(battery, dtype=np.float32) / FULL_ENERGY
    out[:, 3:5] = goal / scale
    out[:, 5:13] = bits
    return out


def relative_features(pos: np.ndarray, goal: np.ndarray, battery: np.ndarray, bits: np.ndarray,
                      d0: np.ndarray) -> np.ndarray:
    """The variant's state, batched: target relative to the robot, d_0, battery, 8 bits. Returns (N, 15) float32.

    Nothing in it depends on absolute position or map size, so what is learnt on small maps holds on large ones.
    d_0 (the task's start-target distance) is the reward's own normaliser: without it the same state earns
    different rewards in different tasks, noise that hides the small value gaps between neighbouring moves.
    """
    rel = (np.asarray(goal, dtype=np.float32) - np.asarray(pos, dtype=np.float32))
    dist = np.sqrt((rel * rel).sum(axis=1))
    out = np.empty((len(pos), RELATIVE_DIM), dtype=np.float32)
    out[:, 0:2] = np.clip(rel / REL_SCALE, -1.0, 1.0)
    out[:, 2:4] = rel / np.maximum(dist, 1e-6)[:, None]
    out[:, 4] = np.minimum(dist / (2.0 * REL_SCALE), 1.0)
    out[:, 5] = np.minimum(np.asarray(d0, dtype=np.float32) / (2.0 * REL_SCALE), 1.0)
    out[:, 6] = np.asarray(battery, dtype=np.float32) / FULL_ENERGY
    out[:, 7:15] = bits
    return out


def ccq_reward(dist: np.ndarray, d0: np.ndarray, arrived: np.ndarray) -> np.ndarray:
    """Eq. (6): 100 * exp(-d_t / d_0) away from the target, 100 on arrival (d_0 > 0 by construction)."""
    r = ARRIVAL_REWARD * np.exp(-np.asarray(dist, dtype=np.float64) / np.maximum(d0, 1e-9))
    return np.where(arrived, ARRIVAL_REWARD, r)


# --------------------------------------------------------------------------- network


class CCQNet(nn.Module):
    """The paper's Q network: three hidden layers of 256 (ReLU) and 8 outputs, one per move."""

    def __init__(self, in_dim: int, hidden: int = HIDDEN) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc3 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, N_ACTIONS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.fc1(x))
        x = torch.relu(self.fc2(x))
        x = torch.relu(self.fc3(x))
        return self.out(x)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --------------------------------------------------------------------------- masked selection and TD target


def masked_argmax(q: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Eq. (8): the best action among the allowed ones; rows with no allowed action give -1."""
    q = np.where(mask, q, -np.inf)
    best = np.argmax(q, axis=-1)
    return np.where(mask.any(axis=-1), best, -1)


def random_allowed(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A uniformly random allowed action per row (the ε branch of ε-greedy stays inside the mask)."""
    noise = rng.random(mask.shape)
    return np.argmax(np.where(mask, noise, -1.0), axis=-1)


def epsilon_greedy(q: np.ndarray, mask: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Masked ε-greedy, batched: both the greedy and the random choice only take allowed moves."""
    greedy = masked_argmax(q, mask)
    explore = rng.random(len(q)) < eps
    return np.where(explore, random_allowed(mask, rng), greedy)


def masked_max_torch(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """max over allowed actions of q; 0 where a row allows none (only terminal rows, whose value is unused)."""
    neg = torch.finfo(q.dtype).min
    best = torch.where(mask, q, torch.full_like(q, neg)).max(dim=1).values
    return torch.where(mask.any(dim=1), best, torch.zeros_like(best))


def td_target(next_q: torch.Tensor, next_mask: torch.Tensor, reward: torch.Tensor, done: torch.Tensor,
              done_value: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. (9): r + γ · max_{a ∈ A_eli(s')} T(s', a); after a terminal transition the next value is `done_value`.

    The max runs over the eligible actions of s' only: an unmasked max would bootstrap from moves into
    walls that the policy can never take (the bug in public DQN code that the unit test guards).
    """
    bootstrap = masked_max_torch(next_q, next_mask)
    return reward + gamma * torch.where(done, done_value, bootstrap)


# --------------------------------------------------------------------------- learner


class LearnerConfig(BaseModel):
    """Hyper-parameters of one CCQ learner (the paper's, apart from what is marked a choice)."""

    model_config = ConfigDict(extra="forbid")

    lr: float = Field(1e-4, gt=0, description="Adam learning rate (paper)")
    batch_size: int = Field(32, ge=1, description="samples per update (paper: 32; the vectorised trainer uses more)")
    gamma: float = Field(0.5, ge=0.0, lt=1.0, description="discount (not in the paper; measured choice, docs/ccq.md)")
    target_sync: int = Field(100, ge=1, description="copy Q into T every this many updates (paper)")
    buffer_size: int = Field(200_000, ge=64, description="replay capacity in transitions")
    learning_starts: int = Field(320, ge=1, description="no update before this many transitions (10 x batch 32)")
    reward_scale: float = Field(0.01, gt=0, description="the network learns Q in units of 100 reward (choice)")
    absorbing_target: bool = Field(True, description="arrival is an absorbing state paying 100 per step (choice)")
    fused_adam: bool = Field(True, description="torch fused Adam kernel (+30 % here)")
    advantage_learning: float = Field(0.0, ge=0.0, lt=1.0, description=(
        "α of advantage learning (Bellemare et al. 2016); 0 = the paper's TD target. ccq-memory only, docs/ccq.md"))


@dataclass
class ReplayBuffer:
    """A ring buffer of transitions in preallocated numpy arrays (no per-transition objects)."""

    capacity: int
    obs_dim: int
    obs: np.ndarray = field(init=False)
    mask: np.ndarray = field(init=False)
    action: np.ndarray = field(init=False)
    reward: np.ndarray = field(init=False)
    next_obs: np.ndarray = field(init=False)
    next_mask: np.ndarray = field(init=False)
    done: np.ndarray = field(init=False)
    done_value: np.ndarray = field(init=False)
    size: int = field(default=0, init=False)
    head: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        c, d = self.capacity, self.obs_dim
        self.obs = np.zeros((c, d), dtype=np.float32)
        self.mask = np.ones((c, N_ACTIONS), dtype=bool)
        self.action = np.zeros(c, dtype=np.int64)
        self.reward = np.zeros(c, dtype=np.float32)
        self.next_obs = np.zeros((c, d), dtype=np.float32)
        self.next_mask = np.zeros((c, N_ACTIONS), dtype=bool)
        self.done = np.zeros(c, dtype=bool)
        self.done_value = np.zeros(c, dtype=np.float32)

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
            next_mask: np.ndarray, done: np.ndarray, done_value: np.ndarray, mask: np.ndarray | None = None) -> None:
        n = len(action)
        idx = (self.head + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.mask[idx] = True if mask is None else mask
        self.action[idx] = action
        self.reward[idx] = reward
        self.next_obs[idx] = next_obs
        self.next_mask[idx] = next_mask
        self.done[idx] = done
        self.done_value[idx] = done_value
        self.head = int((self.head + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        idx = rng.integers(0, self.size, size=n)
        return (self.obs[idx], self.mask[idx], self.action[idx], self.reward[idx], self.next_obs[idx],
                self.next_mask[idx], self.done[idx], self.done_value[idx])


class CCQLearner:
    """Q and T networks, Adam, a replay buffer; `update` runs batched TD steps with the masked target."""

    def __init__(self, in_dim: int, cfg: LearnerConfig | None = None, seed: int = 0,
                 weights: Mapping[str, np.ndarray] | None = None) -> None:
        self.cfg = cfg or LearnerConfig()
        self.in_dim = in_dim
        torch.manual_seed(seed)
        self.q = CCQNet(in_dim)
        if weights is not None:
            load_numpy_weights(self.q, weights)
        self.target = CCQNet(in_dim)
        self.target.load_state_dict(self.q.state_dict())
        self.target.requires_grad_(False)
        try:
            self.opt = torch.optim.Adam(self.q.parameters(), lr=self.cfg.lr, fused=self.cfg.fused_adam)
        except (RuntimeError, TypeError):  # fused needs a recent torch; fall back to the default kernel
            self.opt = torch.optim.Adam(self.q.parameters(), lr=self.cfg.lr)
        self.buffer = ReplayBuffer(self.cfg.buffer_size, in_dim)
        self.rng = np.random.default_rng([int(seed), 0xCC9])
        self.updates = 0
        self.last_loss = float("nan")

    @property
    def arrival_value(self) -> float:
        """Value of the state after arrival, in network units: 0 (terminal) or 100 / (1 - γ) (absorbing)."""
        if not self.cfg.absorbing_target:
            return 0.0
        return ARRIVAL_REWARD * self.cfg.reward_scale / (1.0 - self.cfg.gamma)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.q(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).numpy()

    def act(self, obs: np.ndarray, mask: np.ndarray, eps: float) -> np.ndarray:
        """Masked ε-greedy actions for a batch of states."""
        return epsilon_greedy(self.q_values(obs), mask, eps, self.rng)

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
            next_mask: np.ndarray, arrived: np.ndarray, dead: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Store a batch of transitions; rewards in the paper's units. `dead`: out of energy (terminal, value 0).

        `mask` (the eligible moves in s) is only needed for advantage learning.
        """
        done = np.asarray(arrived, dtype=bool) | np.asarray(dead, dtype=bool)
        done_value = np.where(arrived, self.arrival_value, 0.0).astype(np.float32)
        self.buffer.add(obs, action, np.asarray(reward, dtype=np.float32) * self.cfg.reward_scale, next_obs,
                        next_mask, done, done_value, mask)

    def ready(self) -> bool:
        return self.buffer.size >= max(self.cfg.learning_starts, self.cfg.batch_size)

    def td_targets(self, next_obs: torch.Tensor, next_mask: torch.Tensor, reward: torch.Tensor, done: torch.Tensor,
                   done_value: torch.Tensor, obs: torch.Tensor | None = None, mask: torch.Tensor | None = None,
                   action: torch.Tensor | None = None) -> torch.Tensor:
        """The masked TD targets of a batch from the target network T (no gradient).

        With advantage learning (α > 0) the target also subtracts α (max_{A_eli(s)} T(s, ·) - T(s, a)): the
        value gaps between moves grow by 1 / (1 - α) while the greedy policy stays the same, so that
        approximation error no longer flips the argmax between near-equal moves.
        """
        with torch.no_grad():
            y = td_target(self.target(next_obs), next_mask, reward, done, done_value, self.cfg.gamma)
            alpha = self.cfg.advantage_learning
            if alpha > 0.0 and obs is not None and mask is not None and action is not None:
                tq = self.target(obs)
                y = y - alpha * (masked_max_torch(tq, mask) - tq.gather(1, action[:, None]).squeeze(1))
            return y

    def update(self, n_updates: int = 1, batch_size: int | None = None) -> float:
        """Run `n_updates` TD steps (MSE) on fresh samples; sync T every `target_sync` updates. Returns the loss."""
        bs = batch_size or self.cfg.batch_size
        loss_value = self.last_loss
        for _ in range(n_updates):
            obs, mask, action, reward, next_obs, next_mask, done, done_value = (
                torch.from_numpy(a) for a in self.buffer.sample(bs, self.rng))
            y = self.td_targets(next_obs, next_mask, reward, done, done_value, obs, mask, action)
            q = self.q(obs).gather(1, action[:, None]).squeeze(1)
            loss = torch.nn.functional.mse_loss(q, y)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            self.updates += 1
            if self.updates % self.cfg.target_sync == 0:
                self.target.load_state_dict(self.q.state_dict())
            loss_value = float(loss.detach())
        self.last_loss = loss_value
        return loss_value

    def weights(self) -> dict[str, np.ndarray]:
        return ccq_state_dict_numpy(self.q)


# --------------------------------------------------------------------------- numpy weights


def ccq_state_dict_numpy(model: nn.Module) -> dict[str, np.ndarray]:
    """The evaluation network's weights as float32 numpy arrays, keyed and ordered by `TENSOR_NAMES`."""
    sd = model.state_dict()
    missing = [n for n in TENSOR_NAMES if n not in sd]
    if missing:
        raise ConfigError(f"model is not a CCQNet: missing tensors {missing}")
    return {name: sd[name].detach().cpu().numpy().astype(np.float32, copy=True) for name in TENSOR_NAMES}


def check_weights(weights: Mapping[str, np.ndarray]) -> int:
    """Validate a weight dict (names, shapes, finiteness); returns its input width. Raises ConfigError."""
    missing = [n for n in TENSOR_NAMES if n not in weights]
    if missing:
        raise ConfigError(f"CCQ weights lack tensors {missing}")
    w1 = np.asarray(weights["fc1.weight"])
    if w1.ndim != 2:
        raise ConfigError(f"CCQ weights: fc1.weight must be 2-D, got shape {w1.shape}")
    hidden, in_dim = w1.shape
    expected = {
        "fc1.weight": (hidden, in_dim), "fc1.bias": (hidden,), "fc2.weight": (hidden, hidden), "fc2.bias": (hidden,),
        "fc3.weight": (hidden, hidden), "fc3.bias": (hidden,), "out.weight": (N_ACTIONS, hidden),
        "out.bias": (N_ACTIONS,),
    }
    for name, shape in expected.items():
        arr = np.asarray(weights[name])
        if arr.shape != shape:
            raise ConfigError(f"CCQ weights: {name} has shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"CCQ weights: {name} holds NaN or inf")
    features_for_dim(in_dim)
    return int(in_dim)


def load_numpy_weights(model: nn.Module, weights: Mapping[str, np.ndarray]) -> nn.Module:
    """Copy named numpy arrays into a CCQNet (validated first); returns the model."""
    check_weights(weights)
    sd = {name: torch.from_numpy(np.asarray(weights[name], dtype=np.float32).copy()) for name in TENSOR_NAMES}
    model.load_state_dict(sd)
    return model


def model_from_weights(weights: Mapping[str, np.ndarray]) -> CCQNet:
    """A CCQNet built to the weights' shapes and loaded with them."""
    in_dim = check_weights(weights)
    return load_numpy_weights(CCQNet(in_dim, hidden=int(np.asarray(weights["fc1.weight"]).shape[0])), weights)


def numpy_forward(weights: Mapping[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """The Q values of states `x` ((N, F) or (F,)) with plain numpy: the AP and the robot act without torch."""
    h = np.maximum(x @ weights["fc1.weight"].T + weights["fc1.bias"], 0.0)
    h = np.maximum(h @ weights["fc2.weight"].T + weights["fc2.bias"], 0.0)
    h = np.maximum(h @ weights["fc3.weight"].T + weights["fc3.bias"], 0.0)
    return h @ weights["out.weight"].T + weights["out.bias"]


def weights_nbytes(weights: Mapping[str, np.ndarray], bytes_per_value: int = 4) -> int:
    return int(sum(np.asarray(weights[n]).size for n in TENSOR_NAMES) * bytes_per_value)


# --------------------------------------------------------------------------- checkpoints (the only I/O here)

CHECKPOINT_FORMAT = "bjot-ccq-1"


def save_checkpoint(weights: Mapping[str, np.ndarray], path: str | Path, metadata: Mapping[str, str] | None = None,
                    dtype: str = "float16") -> Path:
    """Write weights as safetensors (no pickle); float16 by default, which halves the shipped size."""
    from safetensors.numpy import save_file

    check_weights(weights)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tensors = {n: np.ascontiguousarray(np.asarray(weights[n]).astype(dtype)) for n in TENSOR_NAMES}
    meta = {"format": CHECKPOINT_FORMAT, "features": features_for_dim(tensors["fc1.weight"].shape[1])}
    meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
    save_file(tensors, str(p), metadata=meta)
    p.chmod(0o644)  # safetensors creates the file private; a shipped checkpoint must be readable by all
    return p


def load_checkpoint(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a safetensors checkpoint into float32 arrays and its metadata; raises ConfigError if unusable."""
    from safetensors import SafetensorError, safe_open

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"CCQ checkpoint {str(p)!r} does not exist (regenerate: python -m policy.train_ccq)")
    try:
        with safe_open(str(p), framework="np") as f:
            meta = dict(f.metadata() or {})
            weights = {n: f.get_tensor(n).astype(np.float32) for n in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise ConfigError(f"CCQ checkpoint {str(p)!r} is unreadable: {e}") from None
    check_weights(weights)
    return {n: weights[n] for n in TENSOR_NAMES}, meta

