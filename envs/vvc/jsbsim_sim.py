"""One JSBSim F-16 for the VVC task (host side; imports no JAX).

Lives in a `HostPool` worker. Created once per env: the FGFDMExec is built,
trimmed once (`simulation/do_simple_trim = 1`, straight and level) and the
trimmed state is saved as the exec's initial conditions; every reset is then
`reset_to_initial_conditions(0)` (~0.05 ms instead of ~4 ms to rebuild and
~13 ms to re-trim) plus restoring what the reset does not restore: the trim
commands and the engine spool (n1, n2), without which the engine would restart
at 100 % n2 and the aircraft would accelerate away from trim.

Action mapping (agent action a ∈ [-1, 1]^3, a = 0 is the trimmed flight):

  a[0] roll-rate command   → fcs/aileron-cmd-norm = a[0]. The F-16 FCS is a
                             roll-rate command system whose error is
                             aileron-cmd-norm − 0.31821·p[rad/s], so ±1 commands
                             ±π rad/s = ±180 °/s (FlyCraft's range).
  a[1] normal-load command → fcs/elevator-cmd-norm = −a[1] for a[1] ≥ 0 and
                             −(4/9)·a[1] for a[1] < 0. The FCS is a g / pitch-
                             rate command system whose stick ends are −1 (pull,
                             +9 g design limit) and +0.44 (push, −4 g): +1 is a
                             full pull, −1 a full push, FlyCraft's nz ∈ [−4, 9].
                             (At 200 m/s the FCS reaches ~4.4 g at full pull;
                             the trimmed pitch-trim-cmd-norm stays applied.)
  a[2] throttle            → fcs/throttle-cmd-norm = T + a[2]·(1 − T) for
                             a[2] ≥ 0 and T·(1 + a[2]) for a[2] < 0, with T the
                             trimmed throttle (~0.366): −1 idle, +1 full.
  rudder                   → fcs/rudder-cmd-norm = 0 (the yaw damper acts alone).

Result per agent step (`RESULT_SPEC`): `raw` = [φ, θ, ψ, v, μ, χ, p, h]
(deg, deg, deg, m/s, deg, deg, deg/s, m): Euler angles, speed = |v_NED|,
flight-path angle μ = atan2(−v_down, v_horizontal), track χ = atan2(v_east,
v_north), body roll rate p, altitude above sea level; `nz` = load factor in g
(+1 in level flight; −accelerations/n-pilot-z-norm); `crashed` = the aircraft
touched the ground (h < crash altitude, or any gear/contact force) in any
substep, since JSBSim's ground reactions make it bounce and `run()` keeps
returning True; `ok` = the simulation stayed finite and bounded (else the last
good state is returned and `ok` is False, which the task treats as a crash).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os

import numpy as np

FT = 0.3048  # m per ft

RESULT_SPEC = {
    "raw": ((8,), np.float32),
    "nz": ((), np.float32),
    "crashed": ((), np.bool_),
    "ok": ((), np.bool_),
}
ACTION_SHAPE = (3,)

# Set before the first FGFDMExec of the process is created: silences JSBSim's banner and logs.
os.environ.setdefault("JSBSIM_DEBUG", "0")


@dataclasses.dataclass(frozen=True)
class F16Config:
    altitude_m: float = 5000.0
    speed_mps: float = 200.0
    heading_deg: float = 0.0
    sim_hz: int = 120  # JSBSim integration rate
    agent_hz: int = 10  # agent step rate; sim_hz / agent_hz substeps per step
    crash_altitude_m: float = 0.0
    model: str = "f16"
    root_dir: str | None = None  # JSBSim data root; None = the one shipped in the wheel

    def __post_init__(self):
        if self.sim_hz % self.agent_hz:
            raise ValueError(f"F16Config: sim_hz ({self.sim_hz}) must be a multiple of agent_hz ({self.agent_hz})")

    @property
    def substeps(self) -> int:
        return self.sim_hz // self.agent_hz


def _unit(x: float) -> float:
    return 0.0 if x != x else (-1.0 if x < -1.0 else (1.0 if x > 1.0 else x))  # NaN → 0, clip to [−1, 1]


def fcs_commands(action, throttle_trim: float) -> tuple[float, float, float]:
    """(aileron-cmd-norm, elevator-cmd-norm, throttle-cmd-norm) for an action in [-1, 1]^3."""
    roll, load, thr = (_unit(float(a)) for a in action[:3])  # plain floats: this runs every step
    aileron = roll
    elevator = 0.0 - load if load >= 0.0 else (4.0 / 9.0) * (0.0 - load)  # (0.0 − x: no −0.0)
    throttle = throttle_trim + thr * (1.0 - throttle_trim) if thr >= 0.0 else throttle_trim * (1.0 + thr)
    return aileron, elevator, throttle


# State the trim produces and a reset must reproduce: (state property, IC property).
# Attitude before body velocities: the IC body velocities are projected with the current attitude.
_IC_MAP = (
    ("attitude/phi-rad", "ic/phi-rad"),
    ("attitude/theta-rad", "ic/theta-rad"),
    ("attitude/psi-rad", "ic/psi-true-rad"),
    ("velocities/u-fps", "ic/u-fps"),
    ("velocities/v-fps", "ic/v-fps"),
    ("velocities/w-fps", "ic/w-fps"),
    ("velocities/p-rad_sec", "ic/p-rad_sec"),
    ("velocities/q-rad_sec", "ic/q-rad_sec"),
    ("velocities/r-rad_sec", "ic/r-rad_sec"),
    ("position/lat-gc-deg", "ic/lat-gc-deg"),
    ("position/long-gc-deg", "ic/long-gc-deg"),
    ("position/h-sl-ft", "ic/h-sl-ft"),
)
_TRIM_COMMANDS = ("fcs/throttle-cmd-norm", "fcs/pitch-trim-cmd-norm", "fcs/roll-trim-cmd-norm", "fcs/yaw-trim-cmd-norm")
_ENGINE_STATE = ("propulsion/engine/n1", "propulsion/engine/n2")
_OBS_PROPS = (
    "attitude/phi-deg",
    "attitude/theta-deg",
    "attitude/psi-deg",
    "velocities/v-north-fps",
    "velocities/v-east-fps",
    "velocities/v-down-fps",
    "velocities/p-rad_sec",
    "position/h-sl-meters",
    "accelerations/n-pilot-z-norm",
)


_BLOWN_UP = 1e7  # magnitude of any observed quantity past which the simulation has diverged


def jsbsim_root_dir(jsbsim) -> str:
    """JSBSim's data (aircraft/, engine/, systems/) as installed with the wheel.

    `get_default_root_dir` searches the interpreter's site-packages only, so a package
    put on `PYTHONPATH` (e.g. `pip install --target`) is not found; its data lies beside
    the module then.
    """
    try:
        return jsbsim.get_default_root_dir()
    except OSError:
        here = os.path.dirname(os.path.abspath(jsbsim.__file__))
        if os.path.isdir(os.path.join(here, "aircraft")):
            return here
        raise


class F16Sim:
    """One trimmed F-16; `reset(seed)` / `step(action)` return `RESULT_SPEC` dicts."""

    def __init__(self, config: F16Config = F16Config()):
        import jsbsim

        self.config = config
        fdm = jsbsim.FGFDMExec(config.root_dir or jsbsim_root_dir(jsbsim))
        fdm.set_debug_level(0)
        if not fdm.load_model(config.model):
            raise RuntimeError(f"JSBSim could not load aircraft {config.model!r}")
        fdm.set_dt(1.0 / config.sim_hz)
        fdm["ic/h-sl-ft"] = config.altitude_m / FT
        fdm["ic/vt-fps"] = config.speed_mps / FT
        fdm["ic/psi-true-deg"] = config.heading_deg
        fdm["ic/gamma-deg"] = 0.0
        fdm["propulsion/set-running"] = -1
        fdm.run_ic()
        fdm["simulation/do_simple_trim"] = 1  # full trim; raises jsbsim.TrimFailureError on failure
        self.fdm = fdm
        self.trim_state = {p: fdm[p] for p, _ in _IC_MAP}
        self.trim_commands = {p: fdm[p] for p in _TRIM_COMMANDS}
        self.engine_state = {p: fdm[p] for p in _ENGINE_STATE}
        self.throttle_trim = self.trim_commands["fcs/throttle-cmd-norm"]
        for p, ic in _IC_MAP:
            fdm[ic] = self.trim_state[p]

        pm = fdm.get_property_manager()
        node = lambda name: pm.get_node(name, False)  # noqa: E731
        self._obs_nodes = [node(p) for p in _OBS_PROPS]
        self._h_node = node("position/h-sl-meters")
        self._gear_node = node("forces/fbz-gear-lbs")
        self._ail = node("fcs/aileron-cmd-norm")
        self._ele = node("fcs/elevator-cmd-norm")
        self._rud = node("fcs/rudder-cmd-norm")
        self._thr = node("fcs/throttle-cmd-norm")
        self._last = None
        self.reset(0)

    def _set_commands(self, aileron: float, elevator: float, throttle: float) -> None:
        self._ail.set_double_value(aileron)
        self._ele.set_double_value(elevator)
        self._rud.set_double_value(0.0)
        self._thr.set_double_value(throttle)

    def _observe(self, crashed: bool, ok: bool) -> dict:
        phi, theta, psi, vn, ve, vd, p, h, npz = (n.get_double_value() for n in self._obs_nodes)
        vh = math.hypot(vn, ve)
        raw = np.array(
            [
                phi,
                theta,
                (psi + 180.0) % 360.0 - 180.0,  # JSBSim ψ ∈ [0, 360) → [−180, 180)
                math.sqrt(vh * vh + vd * vd) * FT,
                math.degrees(math.atan2(-vd, vh)),
                math.degrees(math.atan2(ve, vn)),
                math.degrees(p),
                h,
            ],
            np.float64,
        )
        nz = -npz
        # A diverging simulation may stay finite in float64 yet overflow float32 (or
        # any later square of it): bound it far beyond flight (|h|, |v|, rates < 1e7).
        if not (np.all(np.abs(raw) < _BLOWN_UP) and abs(nz) < _BLOWN_UP):
            ok = False
            if self._last is not None:
                raw, nz = self._last["raw"], self._last["nz"]
            else:  # pragma: no cover
                raw, nz = np.zeros(8), 0.0
        out = {"raw": raw.astype(np.float32), "nz": np.float32(nz), "crashed": bool(crashed), "ok": bool(ok)}
        self._last = out
        return out

    def reset(self, seed: int = 0) -> dict:
        """Back to the trimmed start (deterministic: `seed` is unused)."""
        del seed
        fdm = self.fdm
        for p, v in self.trim_commands.items():
            fdm[p] = v
        self._set_commands(0.0, 0.0, self.throttle_trim)
        fdm.reset_to_initial_conditions(0)
        fdm["propulsion/set-running"] = -1
        for p, v in self.trim_commands.items():
            fdm[p] = v
        for p, v in self.engine_state.items():
            fdm[p] = v
        self._set_commands(0.0, 0.0, self.throttle_trim)
        self._last = None
        return self._observe(crashed=False, ok=True)

    def step(self, action) -> dict:
        self._set_commands(*fcs_commands(action, self.throttle_trim))
        fdm, h_node, gear_node = self.fdm, self._h_node, self._gear_node
        crash_h = self.config.crash_altitude_m
        ok, crashed = True, False
        for _ in range(self.config.substeps):
            ok = fdm.run() and ok
            h = h_node.get_double_value()
            # Contact forces only exist near the ground: read them only there.
            if h < crash_h or (h < 100.0 and gear_node.get_double_value() != 0.0):
                crashed = True
        return self._observe(crashed=crashed, ok=ok)

    def close(self) -> None:
        self.fdm = None


class F16SimFactory:
    """Picklable `HostPool` factory: one `F16Sim` per env."""

    action_shape = ACTION_SHAPE
    action_dtype = np.float32
    result_spec = RESULT_SPEC

    def __init__(self, config: F16Config = F16Config()):
        self.config = config

    def __call__(self, index: int) -> F16Sim:
        return F16Sim(self.config)


@functools.lru_cache(maxsize=8)
def initial_result(config: F16Config = F16Config()) -> dict:
    """The result of a reset (every reset is the same trimmed state), computed in this process."""
    sim = F16Sim(config)
    try:
        return sim.reset(0)
    finally:
        sim.close()
