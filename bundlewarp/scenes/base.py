"""The Scene contract (../shared/DESIGN.md): spec, reset -> Episode, step, constraints, sensors,
nominal controller, success, learned state, and the pieces the mCBF needs from a scene."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..sensors import SensorArray, _to_implement


@dataclass(frozen=True)
class SceneSpec:
    """Static description of a scene.

    dt: seconds per ``Scene.step`` (the control period). horizon: steps per protocol episode.
    control_min / control_max: per-channel input bounds (SI units), length ``control_dim``.
    learn_dim: size of ``learn_state(x)``, laid out ``[q, q̇]`` (configuration, then its rate),
    so a learned model's output ``ż`` holds the configuration acceleration in ``[config_dim:]``.
    relative_degree: of the constraints in the control, 1 (the barrier may depend on all of z,
    ``config_dim == learn_dim``) or 2 (``z = [q, q̇]``, the barrier depends on q only).
    control_scale: per-channel unit of a control change in the safety filter's objective,
        ``min Σ_j ((u_j − u_nom,j)/s_j)²``, or ``None`` (the controls' own units). Scenes whose
        inputs have different units set it (e.g. to the input ranges), so that the filter does not
        pick whichever input is cheapest per unit.
    """

    name: str
    state_dim: int
    control_dim: int
    measurement_dim: int
    learn_dim: int
    config_dim: int
    dt: float
    horizon: int
    control_min: tuple[float, ...]
    control_max: tuple[float, ...]
    constraint_names: tuple[str, ...]
    goal_tolerance: float  # metres: the goal ball used by success and GRS
    relative_degree: int = 2
    control_scale: tuple[float, ...] | None = None


@dataclass
class Episode:
    """One batch of protocol trials: every tensor is ``[N, ...]`` on the scene's device.

    x0: true start states. goal: goal (position first; scene-defined tail such as yaw).
    obstacles: scene-defined geometry (e.g. sphere centre and radius ``[N, 4]``).
    params: randomised physical parameters, one entry per parameter, ``[N, ...]`` each.
    """

    x0: torch.Tensor
    goal: torch.Tensor
    obstacles: torch.Tensor
    params: dict[str, torch.Tensor] = field(default_factory=dict)
    seed: int = 0


#: How ``Scene.step`` treats a control beyond its bounds (:meth:`Scene.set_saturation`).
SATURATIONS = ("clip", "smooth")
#: Width of the smooth saturation's bend, as a share of each channel's half range.
SMOOTH_BAND = 0.1


def smooth_clip(u: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, band: float = SMOOTH_BAND) -> torch.Tensor:
    """A C¹ saturation of ``u [N, m]`` into the open box ``(lo, hi)`` (``[m]`` each): the identity
    on the inner ``1 − band`` of each half range, then ``k + band·tanh((s − k)/band)`` (``s`` the
    normalised distance from the centre, ``k = 1 − band``) up to the bound. Its derivative is 1
    inside, ``sech²(1) ≈ 0.42`` at the bound, positive beyond (decaying as sech²: 2.5e-5 half a
    half range out); a control commanded at the bound applies ``1 − 0.24·band`` of the half
    range. Channels with ``lo == hi`` read ``lo``."""
    mid, half = 0.5 * (hi + lo), 0.5 * (hi - lo)
    s = (u - mid) / torch.where(half > 0, half, torch.ones_like(half))
    k = 1.0 - band
    bent = torch.sign(s) * (k + band * torch.tanh((s.abs() - k).clamp_min(0.0) / band))
    return torch.where(s.abs() <= k, u, mid + half * bent)


def parse_device(device) -> torch.device:
    """``device`` as a ``torch.device``; only CPU and CUDA are accepted."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device: got {device!r}; accepted: 'cpu' or 'cuda[:k]'")
    return dev


class Scene:
    """Base class. A scene holds its constants and the current episode's per-world parameters;
    ``step(x, u)`` is a pure function of its arguments and those parameters."""

    spec: SceneSpec
    sensors: SensorArray
    #: Per-scale overrides of the runner's data, training and protocol sizes
    #: (``bundlewarp.experiments.runner.SCALES`` keys, plus ``horizon`` and ``scene_params``).
    RUN_SCALES: dict[str, dict] = {}
    #: Default HOCBF gains ``{"alpha1": .., "alpha2": ..}`` (1/s) on the scene's time scale; the
    #: runner uses them unless the run sets its own (empty: the runner's 4 1/s).
    CBF_GAINS: dict[str, float] = {}
    #: The nominal policy a run uses unless it names one (``bundlewarp.policies.NOMINALS``): the
    #: scene's own ``nominal_controller`` unless the scene has an obstacle-aware guidance.
    DEFAULT_NOMINAL: str = "straight"
    #: Safe degradation (``bundlewarp.safety.fallback``): the dead-reckoning tube ``Observation.tube``
    #: (state units, finite) past which a degraded world hands over to :meth:`fallback_action`
    #: (the default: only an overflowing tube), and whether
    #: a world with no fault also falls back where the filter cannot certify its step.
    FALLBACK_TUBE: float = 1e6
    FALLBACK_ON_INFEASIBLE: bool = False
    #: Whether :meth:`fallback_action` takes ``last``, the control applied on the step before each
    #: world entered the fallback (a body that must hold its posture, e.g. the worm's bend).
    FALLBACK_TAKES_LAST: bool = False
    #: The ``jacobian`` recipe's linearisations along the data (``bundlewarp.training.learning``):
    #: ``sensitivity`` (``"tape"``, reverse passes, default; ``"central"``, forward differences of
    #: the simulator where its reverse pass is costly) and ``every`` (steps between them; default
    #: the derivative window).
    JACOBIAN_REPLAY: dict = {}
    num_worlds: int
    device: torch.device

    #: Per-world parameters an episode must carry, name -> trailing shape (``[N, *shape]``).
    PARAM_SHAPES: dict[str, tuple[int, ...]] = {}
    #: One of :data:`SATURATIONS` (:meth:`set_saturation`).
    saturation: str = "clip"

    def reset(self, seed: int) -> Episode:
        """Sample one batch of protocol trials (start states, goals, obstacles, parameters)."""
        raise NotImplementedError(_to_implement(self, "reset(seed) -> Episode"))

    # -- control saturation --------------------------------------------------------------------
    def set_saturation(self, mode: str) -> None:
        """How :meth:`step` treats a control beyond ``spec.control_min/max``.

        ``"clip"`` (default, the plant): the control is clamped to its bounds, so the gradient of
        anything downstream with respect to a control on or beyond its bound is exactly zero
        (and a finite difference there is one-sided). ``"smooth"``: the control passes through
        :func:`smooth_clip` first (identity on the inner 90 % of each half range, a tanh bend to
        the bound), so every control has a nonzero gradient, at the price of applying slightly
        less than the bound when the bound is commanded. The safety filter's box keeps filtered
        controls inside the bounds either way; the internal limits of a plant (rotor speeds,
        muscle activations in [0, 1]) stay hard."""
        if mode not in SATURATIONS:
            raise ValueError(f"saturation: got {mode!r}; accepted: {SATURATIONS}")
        self.saturation = mode

    def saturate(self, u: torch.Tensor) -> torch.Tensor:
        """``u [N, m]`` as :meth:`step` passes it to the plant's own clamp (:meth:`set_saturation`)."""
        if self.saturation == "clip":
            return u
        return smooth_clip(u, *self.control_bounds(u))

    def control_bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(lo [m], hi [m])``: ``spec.control_min/max`` in ``like``'s dtype on its device, made once
        per (device, dtype) and kept (read every step: do not modify them)."""
        box = self.__dict__.setdefault("_control_bounds", {})
        key = (like.device, like.dtype)
        if key not in box:
            box[key] = tuple(torch.tensor(b, dtype=like.dtype, device=like.device)
                             for b in (self.spec.control_min, self.spec.control_max))
        return box[key]

    def clamp_control(self, u: torch.Tensor) -> torch.Tensor:
        """``u [N, m]`` clamped to the control box (:meth:`control_bounds`)."""
        lo, hi = self.control_bounds(u)
        return torch.maximum(torch.minimum(u, hi), lo)

    # -- input checks shared by the scenes -----------------------------------------------------
    def check_tensor(self, name: str, t, width: int) -> None:
        """Raise unless ``t`` is a finite float32 ``[N, width]`` tensor on the scene's device."""
        n = self.num_worlds
        if not isinstance(t, torch.Tensor) or t.shape != (n, width):
            raise ValueError(f"{name}: got shape {tuple(getattr(t, 'shape', ()))}; accepted: ({n}, {width})")
        if t.dtype != torch.float32 or t.device != self.device:
            raise ValueError(f"{name}: got {t.dtype} on {t.device}; accepted: torch.float32 on {self.device}")
        if not torch.isfinite(t).all():
            raise ValueError(f"{name}: contains NaN or inf")

    def check_params(self, params: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Validate an episode's parameters against ``PARAM_SHAPES``; returns detached copies."""
        n = self.num_worlds
        for k, shape in self.PARAM_SHAPES.items():
            t = params.get(k)
            if not isinstance(t, torch.Tensor) or t.shape != (n, *shape) or t.device != self.device \
                    or t.dtype != torch.float32 or not torch.isfinite(t).all():
                raise ValueError(f"params[{k!r}]: need a finite float32 tensor {(n, *shape)} on {self.device}")
        return {k: params[k].detach().clone() for k in self.PARAM_SHAPES}

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x [N, state_dim]``, ``u [N, control_dim]`` -> ``x_next`` one ``spec.dt`` later,
        differentiable in x and u. Controls beyond the bounds saturate (:meth:`set_saturation`:
        clipped by default, with zero gradient there)."""
        raise NotImplementedError(_to_implement(self, "step(x [N, n], u [N, m]) -> x_next [N, n]"))

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """True safety margins ``h [N, c]``, safe when ``>= 0`` (metres or radians)."""
        raise NotImplementedError(_to_implement(self, "constraints(x [N, n]) -> h [N, c]"))

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        """``z [N, learn_dim]``, laid out ``[q, q̇]``."""
        raise NotImplementedError(_to_implement(self, "learn_state(x [N, n]) -> z [N, learn_dim]"))

    def symmetry(self):
        """The group acting on the learned state that the dynamics respect (a
        :mod:`bundlewarp.symmetry` invariance), or ``None``."""
        return None

    def dynamics_prior(self):
        """An ``nn.Module`` ``prior(z, u) -> ż`` the learned model adds its network to (e.g. a
        nominal rigid-body model with the published constants, so the network learns only what
        the learner cannot know: payload, friction), or ``None``. It must be affine in u for the
        filter's rows to stay exact."""
        return None

    def input_structure(self) -> torch.Tensor | None:
        """``[learn_dim, control_dim]`` bool: which learned-state derivatives each input can move
        (known actuator wiring, e.g. a generator's ramp acts on its own node only), or ``None``
        (unknown: the learned input matrix is dense). The control-affine model is zero elsewhere."""
        return None

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """What the protocol's goal and path length refer to, ``[N, p]`` (a position in metres for
        the robots); ``Episode.goal[:, :p]`` is its goal."""
        raise NotImplementedError(_to_implement(self, "position(x [N, n]) -> [N, p]"))

    def constraint_units(self) -> tuple[str, ...]:
        """The unit of each margin of :meth:`constraints`, in ``spec.constraint_names`` order
        (``"m"``, ``"rad"``, ``"°C"``, ``"Hz"`` ...; plots never put two units on one axis).
        Default: metres for every row."""
        return ("m",) * len(self.spec.constraint_names)

    def obstacle_boxes(self, episode: Episode) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Box obstacles to draw in the trajectory plot as ``(centres [N, K, 3], half extents
        [N, K, 3])`` metres (axis-aligned), or ``None`` when the scene's obstacles are not boxes."""
        return None

    def obstacle_spheres(self, episode: Episode) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Obstacles to draw in the trajectory plot as ``(centres [N, K, 3], radii [N, K])`` metres
        (``[N, 3]``, ``[N]`` for one obstacle), or ``None`` when the scene has no spatial obstacle."""
        return None

    def nominal_controller(self, z_hat: torch.Tensor, episode: Episode) -> torch.Tensor:
        """``u_nom [N, m]`` from the estimated learned state (never the true state)."""
        raise NotImplementedError(_to_implement(self, "nominal_controller(z_hat [N, d], episode) -> u_nom [N, m]"))

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[N] bool`` by the protocol's criteria from a rollout record (``"x": [T+1, N, n]``)."""
        raise NotImplementedError(_to_implement(self, "success(record) -> [N] bool"))

    def fallback_action(self, obs, hold: torch.Tensor | None = None) -> torch.Tensor:
        """``u [N, m]``: the scene's safe degradation (hover, brake, the safe-side input) from an
        :class:`~bundlewarp.loop.Observation` only (never the true state), for the worlds whose
        sensors can no longer certify a step. ``hold``: the fallback's memory from
        :meth:`fallback_hold` (by default ``[N, d]``, the learned-state estimate latched when each
        world entered the fallback; a scene that overrides it defines its layout), or ``None``. A scene with
        ``FALLBACK_TAKES_LAST`` also takes ``last [N, m]``, the control applied on the step before
        each world entered the fallback (latched the same way)."""
        raise NotImplementedError(f"scene {self.spec.name!r}: no fallback_action defined")

    def fallback_hold(self, obs, hold: torch.Tensor | None, entering: torch.Tensor,
                      active: torch.Tensor) -> torch.Tensor:
        """The fallback's memory ``hold`` for this step, handed to :meth:`fallback_action`: from the
        last step's (``None`` at an episode's first step), ``entering [N]`` bool (the worlds that
        enter the fallback now) and ``active [N]`` bool (the worlds on it now, entering included).
        Default ``[N, d]``: the learned-state estimate latched on entry (a place to hold)."""
        return obs.z_hat.clone() if hold is None else torch.where(entering[:, None], obs.z_hat, hold)

    # -- what the measurement-aware barrier needs ---------------------------------------------
    def state_measurement(self, y: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The learned state as read from the measurement: ``(z_meas [N, d], z_radius [N, d])``,
        ``z_radius`` bounding ``|z_meas − z|`` per component (from the fiber radius bound)."""
        raise NotImplementedError(_to_implement(self, "state_measurement(y [N, k], radius [N, k]) "
                                                      "-> (z_meas [N, d], z_radius [N, d])"))

    def estimator_radius(self, z_radius: torch.Tensor) -> torch.Tensor:
        """``[N, d]``: the radius by which the state estimator weighs the reading (its measurement
        variance is ``radius²/3``). Default the certified ``z_radius``. A scene whose certified
        radius is mostly a deterministic worst case (e.g. a delay compensated by a rate bound)
        rather than noise may return the noise part only: the filter still gets ``z_radius``."""
        return z_radius

    def environment_estimate(self, y: torch.Tensor, radius: torch.Tensor, z_meas: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """What the sensors say about the environment, ``(env [N, e], env_radius [N])``, with
        ``env_radius`` bounding ``‖env − env_true‖`` (e.g. the obstacle centre in world frame)."""
        raise NotImplementedError(_to_implement(self, "environment_estimate(y, radius, z_meas) "
                                                      "-> (env [N, e], env_radius [N])"))

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """Nominal barrier ``b0(z, env) -> [N, c]`` (depends on the configuration part of z),
        differentiable in both; ``b0 >= 0`` is the safe set."""
        raise NotImplementedError(_to_implement(self, "barrier(z [N, d], env [N, e]) -> b0 [N, c]"))
