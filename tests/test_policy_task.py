"""The pick-and-place task: events, a success check that cannot be fooled, and the scripted demonstrator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from policy.rollout import Observation, RolloutConfig, ScriptedController, run_episode
from policy.scripted import PHASES, ScriptedConfig
from teleserver.sim.task import TaskConfig, TaskMonitor, set_block_pose
from teleserver.sim.physics import MujocoSim
from teleserver.sim.scene import SceneConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.server.app import TeleServer
from teleproto.messages import SceneReply

NO_CAMERAS = RolloutConfig(cameras=())


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_scripted_demonstrator_picks_and_places(seed):
    ep = run_episode(seed, ScriptedController(), NO_CAMERAS)
    r = ep.result
    assert r.success, r.reason
    ev = r.events
    assert ev.grasp is not None and ev.lift is not None and ev.release is not None and ev.drop is None
    assert ev.grasp <= ev.lift < ev.release
    assert ev.struck is None  # (seed 0's palm brushes the table, 3.7 N: under the strike force)
    assert r.steps == TaskConfig().steps == len(ep.forces_n)
    # Forces recorded at every step, and the grasp is gentle: the closing fingers stop near the 1 N target.
    grasp = ep.forces_n[ev.lift:ev.release]
    assert grasp[:, :3].max(axis=1).min() > 0.05  # held all the way
    assert np.median(grasp[:, 0]) < 3.0


def test_grasp_force_target_sets_how_hard_the_demonstrator_squeezes():
    soft = run_episode(3, ScriptedController(ScriptedConfig(grasp_force_n=0.6)), NO_CAMERAS)
    firm = run_episode(3, ScriptedController(ScriptedConfig(grasp_force_n=2.0)), NO_CAMERAS)
    assert soft.result.success and firm.result.success
    s, f = (e.forces_n[e.result.events.grasp:e.result.events.release, :3].sum(1).mean() for e in (soft, firm))
    assert f > 1.5 * s


class _WrongBasket(ScriptedController):
    """Plans the release over a basket 25 cm to the right of the real one: the block lands beside it."""

    def __init__(self):
        super().__init__(scene=dataclasses.replace(SceneConfig(), basket_center=(0.42, 0.01)))


class _NeverLetsGo(ScriptedController):
    """Keeps the fingers closed after lowering the block into the basket."""

    def act(self, obs):
        q = super().act(obs)
        if self.demo.phase in ("release", "retreat"):
            q[7:] = self._held
        else:
            self._held = q[7:].copy()
        return q


def test_success_check_rejects_a_block_dropped_beside_the_basket():
    r = run_episode(3, _WrongBasket(), NO_CAMERAS).result
    assert not r.success
    assert r.events.lift is not None and r.events.drop is not None and r.events.release is None
    assert r.reason == "the block is not inside the basket"


def test_success_check_rejects_a_block_still_held():
    r = run_episode(3, _NeverLetsGo(), NO_CAMERAS).result
    assert not r.success
    assert r.touching_at_end and r.reason == "the robot still touches the block"


def test_success_check_rejects_a_block_that_was_never_lifted():
    """A block placed in the basket by a teleport (or one that starts there) was not picked."""
    sim = MujocoSim(SceneConfig(), seed=0)
    mon = TaskMonitor(sim)
    set_block_pose(sim, (0.42, 0.26, 0.03))
    for _ in range(50):
        sim.step(10)
        mon.update()
    r = mon.result()
    assert mon.inside_basket(np.array(r.block_position))
    assert not r.success and r.reason == "the block was never lifted"


def test_the_arm_driven_into_the_table_is_a_strike_and_stays_off_the_wire():
    """Seed 13: the demonstrator's side grasp drives the forearm (link4) into the table during the reach (~270 N),
    so the hand never reaches the block. The monitor records the first step over the strike force."""
    task = TaskConfig()
    ctl = ScriptedController(task=task)
    with SimDriver(SimDriverConfig(mode="lockstep", seed=13, cameras=(), task=task)) as drv:
        sim = drv.sim
        lenient = TaskMonitor(sim, TaskConfig(strike_force_n=1000.0))  # the same physics, a higher threshold
        ctl.reset(sim.block, drv.scene_status().task)
        for k in range(150):  # the approach and the reach
            st = drv.read_state()
            drv.send_target(ctl.act(Observation(k, k * task.dt, st.q, st.fingertip_forces, {}, sim.block)))
            drv.step(steps=int(round(task.dt / sim.timestep)))
            lenient.update()
        status = drv.scene_status()
    struck = status.result.events.struck
    assert struck is not None and 99 <= struck < 149, struck  # in the reach (steps 99-148)
    assert lenient.result().events.struck is None and 100 < lenient.strike_force_n() < 1000
    # The SceneReply carries the protocol's events only: a client that knows no `struck` still reads the reply.
    reply = TeleServer._scene_reply("status", status, "")
    assert "struck" not in reply.events and SceneReply.decode(reply.encode()).events == reply.events


def test_phases_fill_the_episode():
    assert sum(d for _, d in PHASES) == pytest.approx(TaskConfig().duration_s)
    with pytest.raises(ValueError, match="steps"):
        TaskConfig(steps=0)
    with pytest.raises(ValueError, match="grasp_force_n"):
        ScriptedConfig(grasp_force_n=50)
