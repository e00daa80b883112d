"""The force-critical task variants (fragile, heavy): seeded, recorded thresholds, a success check that a broken
or slipped block cannot pass, the scripted demonstrator succeeding at both, and the scene reset choosing them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from policy.rollout import RolloutConfig, ScriptedController, run_episode
from policy.scripted import ScriptedConfig
from teleproto.messages import SceneReply, SceneRequest
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.sim.physics import MujocoSim
from teleserver.sim.scene import BlockSpec, SceneConfig
from teleserver.sim.task import BROKEN_RGBA, TaskConfig, TaskMonitor

FRAGILE, HEAVY = TaskConfig(variant="fragile"), TaskConfig(variant="heavy")


def rollout(task: TaskConfig, seed: int, controller: ScriptedController | None = None):
    return run_episode(seed, controller or ScriptedController(task=task), RolloutConfig(task=task, cameras=()))


class _Unaware(ScriptedController):
    """The pick-and-place demonstrator (each finger to grasp_force_n), blind to the episode's threshold."""

    def reset(self, block, task=None):
        self.demo.reset(block)


def test_the_draw_is_seeded_in_range_and_leaves_the_default_task_alone():
    assert TaskConfig().episode(7).block_physics is None  # pick_place: the scene as it always was
    a, b = FRAGILE.episode(7), FRAGILE.episode(7)
    assert a == b and 1.5 <= a.break_force_n <= 3.0 and a.slip_force_n is None
    limits = {FRAGILE.episode(s).break_force_n for s in range(20)}
    assert len(limits) == 20 and min(limits) < 1.8 and max(limits) > 2.7  # spread over the range
    h = HEAVY.episode(7)
    assert 2.0 <= h.slip_force_n <= 3.5
    # slip force = weight / friction: a summed grip below it cannot hold the block
    assert h.block_physics.mass_kg * 9.81 / h.block_physics.friction == pytest.approx(h.slip_force_n, rel=1e-4)
    # the colour shows the threshold; the pose and size are the seed's in every variant
    assert FRAGILE.episode(1).block_physics.rgba != FRAGILE.episode(2).block_physics.rgba
    sims = [MujocoSim(SceneConfig(), 7, block_physics=t.episode(7).block_physics) for t in (TaskConfig(), HEAVY)]
    assert sims[0].block == sims[1].block == BlockSpec.sample(7, SceneConfig().block)
    m = sims[1].model
    assert m.body_mass[m.body("block").id] == pytest.approx(h.block_physics.mass_kg)
    assert m.geom_friction[m.geom("block").id][0] == pytest.approx(0.4)


def test_a_monitor_refuses_a_simulation_without_the_variants_block():
    with pytest.raises(ValueError, match="block_physics"):
        TaskMonitor(MujocoSim(SceneConfig(), 3), FRAGILE)
    with pytest.raises(ValueError, match="unknown task 'glass'; choose from pick_place, fragile, heavy"):
        TaskConfig(variant="glass")


def test_fragile_the_demonstrator_succeeds_under_the_limit_and_a_firm_grasp_breaks_the_block():
    seed = 3
    gentle = rollout(FRAGILE, seed).result
    limit = FRAGILE.episode(seed).break_force_n
    assert gentle.success, gentle.reason
    assert 0 < gentle.peak_force_n < limit and gentle.events.broke is None
    assert gentle.task == {"variant": "fragile", "seed": seed, "break_force_n": limit, "block_mass_kg": 0.05,
                           "block_friction": 1.0}
    # The pick-and-place grasp (1 N per finger) carries the block into the basket, but it broke on the way.
    ep = rollout(FRAGILE, seed, _Unaware(task=FRAGILE))
    r = ep.result
    assert r.events.broke is not None and r.events.release is not None and r.peak_force_n > limit
    assert not r.touching_at_end and r.block_speed_mps < 0.05
    sim = MujocoSim(SceneConfig(), seed, block_physics=FRAGILE.episode(seed).block_physics)
    assert TaskMonitor(sim, FRAGILE).inside_basket(np.array(r.block_position))  # where a success would lie
    assert not r.success and r.reason.startswith(f"the block broke at step {r.events.broke}")
    # On the pick-and-place task the same grasp succeeds: the limit is what failed it.
    assert rollout(TaskConfig(), seed, _Unaware()).result.success


def test_a_broken_block_turns_dark():
    drv = SimDriver(SimDriverConfig(mode="lockstep", seed=3, cameras=(), task=FRAGILE))
    ctl = _Unaware(task=FRAGILE)
    with drv:
        ctl.reset(drv.sim.block)
        geom = drv.sim.model.geom("block").id
        assert tuple(drv.sim.model.geom_rgba[geom]) == pytest.approx(FRAGILE.episode(3).block_physics.rgba)
        for k in range(250):
            st = drv.read_state()
            drv.send_target(ctl.demo.act(k, st.q, st.fingertip_forces))
            drv.step(steps=10)
        assert drv.scene_status().result.events.broke is not None
        assert tuple(drv.sim.model.geom_rgba[geom]) == pytest.approx(BROKEN_RGBA)


def test_heavy_the_demonstrator_holds_it_and_a_weak_grip_lets_it_slip():
    seed = 7
    r = rollout(HEAVY, seed).result
    assert r.success, r.reason
    slip = HEAVY.episode(seed).slip_force_n
    weak = rollout(HEAVY, seed, _Unaware(ScriptedConfig(grasp_force_n=0.5), HEAVY)).result
    assert not weak.success and (weak.events.lift is None or weak.events.drop is not None)
    assert weak.peak_force_n < 2 * slip  # it squeezed, just not enough
    # the same weak grip carries the light block of the pick-and-place task
    assert rollout(TaskConfig(), seed, _Unaware(ScriptedConfig(grasp_force_n=0.5))).result.success


def test_scene_reset_switches_the_variant_and_reports_the_threshold():
    with SimDriver(SimDriverConfig(mode="lockstep", seed=0, cameras=())) as drv:
        assert drv.scene_status().task.variant == "pick_place"
        st = drv.reset_scene(5, task="fragile")
        assert st.task == FRAGILE.episode(5) and st.result.task["break_force_n"] == st.task.break_force_n
        assert drv.reset_scene(6).task.variant == "fragile"  # the variant stays until changed
        assert drv.reset_scene(6, task="pick_place").task.block_physics is None
        with pytest.raises(ValueError, match="unknown task"):
            drv.reset_scene(6, task="glass")
    req = SceneRequest(client_id="op", action="reset", seed=5, task="heavy")
    assert SceneRequest.decode(req.encode()).task == "heavy"
    reply = SceneReply(ok=True, action="status", reason="", task="fragile", forces_n={"break_force_n": 2.1},
                       events={"broke": 12})
    back = SceneReply.decode(reply.encode())
    assert back.task == "fragile" and back.forces_n == {"break_force_n": 2.1} and back.events == {"broke": 12}


def test_a_live_run_reports_its_broken_blocks_and_peak_forces_as_lockstep_rollouts_do(tmp_path):
    """`policy eval --live`: a fragile live run's broken blocks, drawn thresholds and peak forces reach the group
    (its outcome table counted none before), as write_report writes them."""
    from policy.evaluate import EvalConfig, live_group
    from policy.live_eval import LiveEpisode, LiveEvalConfig, LiveEvalResult, write_report

    forces = [[0.0] * 5] * 10 + [[1.0, 0.8, 0.6, 0.0, 0.0]] * 20
    eps = [LiveEpisode(1000, False, "the block broke at step 157", {"grasp": 150, "broke": 157}, [0.4, 0.0, 0.0, 0.02],
                       8.5, "policy", "fragile", {"break_force_n": 2.59, "peak_force_n": 3.3}, forces),
           LiveEpisode(1001, True, "block in the basket", {"grasp": 150, "lift": 170, "release": 300},
                       [0.4, 0.0, 0.0, 0.02], 8.5, "policy", "fragile", {"break_force_n": 2.1, "peak_force_n": 1.2},
                       forces)]
    write_report(LiveEvalResult(LiveEvalConfig(name="act-live", seeds=(1000, 1001), task="fragile"), eps),
                 tmp_path, ["policy", "live-eval"])
    g, _ = live_group(tmp_path / "results.json", EvalConfig(episodes=2))
    assert (g.successes, g.broke) == (1, 1) and g.outcomes == [False, True]
    assert g.struck is None  # not on the wire: the report says n/a, not 0
    from teleserver.provenance import provenance

    assert json.loads((tmp_path / "results.json").read_text())["provenance"] == provenance()  # the code behind it
    assert g.peak_forces_n == [3.3, 1.2]
    assert g.tasks == [{"variant": "fragile", "seed": 1000, "break_force_n": 2.59},
                       {"variant": "fragile", "seed": 1001, "break_force_n": 2.1}]
