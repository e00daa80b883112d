"""The robot backends by name: what each is made of, the configuration it takes, and how it is built.

`BackendConfig` is the `[backend]` table of a deployment file (`teleserver serve --config`): the backend's name,
the simulation's process layout, and the real parts' configurations (used only by the backends that have them).
`build` turns it, with the server's simulation configuration, into the RobotDriver the server drives.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from teleserver.drivers.base import RobotDriver
from teleserver.drivers.composite import ArmHandDriver, SimArmPart, SimHandPart, robot_limits
from teleserver.drivers.inspire import InspireConfig, InspireHand
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.drivers.xarm import XArmArm, XArmConfig
from teleserver.haptics.calibration import ForceProfile

BackendName = Literal["sim", "xarm+inspire", "sim-arm+inspire", "xarm+sim-hand"]
Layout = Literal["split", "inprocess"]


@dataclass(frozen=True)
class Backend:
    """One backend: which arm and hand it drives (real or simulated)."""

    arm: Literal["xarm", "sim"]
    hand: Literal["inspire", "sim"]
    description: str


BACKENDS: dict[str, Backend] = {
    "sim": Backend("sim", "sim", "the MuJoCo simulation of arm, hand and task (default)"),
    "xarm+inspire": Backend("xarm", "inspire", "the real xArm7 and the real Inspire hand"),
    "sim-arm+inspire": Backend("sim", "inspire", "the real hand on the simulated arm (bench tests of the hand)"),
    "xarm+sim-hand": Backend("xarm", "sim", "the real arm with a simulated hand (no cameras: the scene would lie)"),
}
LAYOUTS: tuple[str, ...] = ("split", "inprocess")


@dataclass(frozen=True)
class BackendConfig:
    kind: BackendName = "sim"
    # The simulation ("sim"): split runs physics, cameras and JPEG encoding in a process of its own (the control
    # loop alone in this one); inprocess runs it on threads here. The mixed backends keep their simulated part
    # in process: it is the hand or the arm alone, with no cameras to render beside a real arm.
    layout: Layout = "split"
    arm: XArmConfig = field(default_factory=XArmConfig)  # a real arm (kind xarm+...)
    hand: InspireConfig = field(default_factory=InspireConfig)  # a real hand (kind ...+inspire)
    # The real hand's force profile (name or JSON file); none: Table 1 of the RH56 manual.
    calibration: str | None = None

    @property
    def backend(self) -> Backend:
        return BACKENDS[self.kind]


def check(cfg: BackendConfig, require_address: bool = True) -> None:
    """ValueError when the backend cannot be built as configured (before any hardware is contacted)."""
    if cfg.kind not in BACKENDS:
        raise ValueError(f"unknown robot backend {cfg.kind!r}; valid: {', '.join(BACKENDS)}")
    if cfg.layout not in LAYOUTS:
        raise ValueError(f"unknown layout {cfg.layout!r}; valid: {', '.join(LAYOUTS)}")
    if require_address and cfg.backend.arm == "xarm" and not cfg.arm.ip:
        raise ValueError(f"backend {cfg.kind} drives a real xArm: give its address (backend.arm.ip, --arm-ip)")


def build(cfg: BackendConfig, sim: SimDriverConfig | None = None, sim_process=None,
          profile: ForceProfile | str | None = None, require_address: bool = True) -> RobotDriver:
    """The RobotDriver for `cfg`. `sim` configures the simulated parts (the whole robot for "sim"); the split
    layout's process takes `sim_process` (a SimProcessConfig whose `worker.sim` is replaced by `sim`); `profile`
    (default `cfg.calibration`) is the real hand's motor value -> N table."""
    check(cfg, require_address)
    sim_cfg = sim or SimDriverConfig()
    profile = cfg.calibration if profile is None else profile
    if cfg.kind == "sim":
        if cfg.layout == "inprocess":
            return SimDriver(sim_cfg)
        from teleserver.drivers.sim_process import SimProcessConfig, SimProcessDriver

        proc = sim_process or SimProcessConfig()
        return SimProcessDriver(dataclasses.replace(proc, worker=dataclasses.replace(proc.worker, sim=sim_cfg)))
    if sim_cfg.mode != "realtime":
        raise ValueError("a real part needs the simulator in realtime mode (one wall clock)")
    if cfg.kind == "sim-arm+inspire":
        return ArmHandDriver(SimArmPart(SimDriver(sim_cfg)), InspireHand(cfg.hand), profile=profile)
    limits = robot_limits(cfg.arm.joint4)
    if cfg.kind == "xarm+inspire":
        return ArmHandDriver(XArmArm(cfg.arm), InspireHand(cfg.hand), profile=profile, limits=limits)
    # A real arm: the simulated scene's cameras would show a simulated arm, so they are not rendered at all.
    sim_only_hand = SimDriver(dataclasses.replace(sim_cfg, cameras=()))
    return ArmHandDriver(XArmArm(cfg.arm), SimHandPart(sim_only_hand), profile=profile, limits=limits)


def make_driver(backend: str, *, sim: SimDriverConfig | None = None, arm: XArmConfig | None = None,
                hand: InspireConfig | None = None, profile: ForceProfile | str | None = None,
                layout: str = "inprocess", sim_process=None) -> RobotDriver:
    """`build` from loose arguments (tests, benchmarks), an arm without an address allowed (built, not
    connected): `backend` a BACKENDS name, `layout` split | inprocess."""
    cfg = BackendConfig(kind=backend, layout=layout, arm=arm or XArmConfig(), hand=hand or InspireConfig())  # type: ignore[arg-type]
    return build(cfg, sim, sim_process, profile, require_address=False)
