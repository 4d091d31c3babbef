"""The SDD Planner's model configuration (a frozen dataclass whose cross-field rules are checked
when it is built) and the presets' model sizes."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

ATTENTION_VARIANTS = ("uniform", "static", "learnable")  # the paper's Table IV


def check_field_types(obj) -> None:
    """A dataclass field holding a value of another type than its default's (a TOML value of the
    wrong type) is a ValueError naming it: bad input, not a crash further on."""
    for f in fields(obj):
        v, d = getattr(obj, f.name), f.default
        ok = (isinstance(v, bool) if isinstance(d, bool) else
              isinstance(v, (int, float)) and not isinstance(v, bool) if isinstance(d, float) else
              isinstance(v, int) and not isinstance(v, bool) if isinstance(d, int) else isinstance(v, type(d)))
        if not ok:
            raise ValueError(f"{f.name} must be {type(d).__name__}, got {v!r}")


@dataclass(frozen=True)
class ModelConfig:
    d_model: int = 64             # D, feature dimension (the paper: 128)
    heads: int = 4                # H, attention heads (the paper: 8)
    st_layers: int = 1            # spatio-temporal (A_t x A_s) fusion blocks over agent-time tokens
    agent_layers: int = 1         # distance-aware multi-head self-attention blocks over agents
    fusion_layers: int = 1        # self-attention over all scene tokens (multi-source fusion)
    denoiser_layers: int = 3      # adaLN transformer blocks of eps_theta
    denoiser_d_model: int = 0     # the denoiser's width (0: d_model); a student narrower in the
    denoiser_heads: int = 0       # denoiser than in the encoder reads z_style through its projections
    chunk: int = 5                # waypoints per denoiser token (50 waypoints -> 10 tokens)
    attention: str = "learnable"  # uniform | static | learnable (distance-aware attention variant)
    kappa_init: float = 0.1       # section IV-B: kappa initialised at 0.1, constrained to (0, 1]
    gamma: float = 0.05           # section IV-B: temporal attenuation coefficient
    perception_range: float = 80.0  # m: pairwise distances beyond it count as infinite
    time_stride: int = 2          # the encoder reads every k-th history step (t0 always): 2 -> 5 Hz
    ego_history: bool = False     # read the ego's past poses (False: only its current state, as in
                                  # PlanTF; a planner that sees its own past copies it in closed loop)
    ego_state: str = "speed"      # the ego's current state the encoder reads: "speed" (position, heading
                                  # and speed) or "full" (+ acceleration and yaw rate, which a closed-loop
                                  # planner copies back from its own controller)
    route_token: bool = True      # a token (and a denoiser conditioning term) from the route centreline
                                  # ahead: without it a CPU-sized teacher drives straight through curves
    # input shapes; they must match the dataset (checked when a model meets a dataset)
    history: int = 20             # past steps (the time axis has history + 1 entries)
    future: int = 50              # T_pred
    max_agents: int = 32          # N
    max_lanes: int = 32
    lane_points: int = 20
    max_lights: int = 8
    route_points: int = 16

    def __post_init__(self):
        check_field_types(self)
        if self.d_model % self.heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by heads {self.heads}")
        if min(self.denoiser_d_model, self.denoiser_heads) < 0:
            raise ValueError("denoiser_d_model and denoiser_heads must be >= 0 (0: the encoder's)")
        if self.den_dim % self.den_heads:
            raise ValueError(f"denoiser width {self.den_dim} must be divisible by its heads {self.den_heads}")
        if self.future % self.chunk:
            raise ValueError(f"future {self.future} must be divisible by chunk {self.chunk}")
        if self.ego_state not in ("speed", "full"):
            raise ValueError(f"ego_state must be 'speed' or 'full', got {self.ego_state!r}")
        if self.attention not in ATTENTION_VARIANTS:
            raise ValueError(f"attention must be one of {ATTENTION_VARIANTS}, got {self.attention!r}")
        if not 0 < self.kappa_init <= 1:
            raise ValueError("kappa_init must be in (0, 1]")
        if min(self.st_layers, self.agent_layers, self.fusion_layers) < 0 or self.denoiser_layers < 1:
            raise ValueError("layer counts must be >= 0 (denoiser >= 1)")
        if not 1 <= self.time_stride <= self.history:
            raise ValueError("time_stride must be in [1, history]")
        if not 1 <= self.max_agents <= 100:
            raise ValueError("max_agents must be in [1, 100] (the paper's N <= 100)")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in fields(cls)}
        d = dict(d)
        d.setdefault("ego_history", True)   # configs written before these fields existed read the ego's
        d.setdefault("ego_state", "full")   # past and its full current state, and had no route token
        d.setdefault("route_token", False)
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config keys {sorted(unknown)}")
        return cls(**d)

    @property
    def den_dim(self) -> int:
        """The denoiser's width: denoiser_d_model, or the encoder's d_model when 0."""
        return self.denoiser_d_model or self.d_model

    @property
    def den_heads(self) -> int:
        return self.denoiser_heads or self.heads

    @property
    def encoder_steps(self) -> int:
        """Length of the encoder's time axis: t0 and every time_stride-th step before it."""
        return self.history // self.time_stride + 1

    def input_shapes(self) -> dict:
        return {k: getattr(self, k) for k in ("history", "future", "max_agents", "max_lanes", "lane_points", "max_lights", "route_points")}
