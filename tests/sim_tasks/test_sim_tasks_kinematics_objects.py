"""OMX kinematics against the MuJoCo model, and the nine objects as compiled bodies on the real table."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim.kinematics.omx import OMX_LIMITS, OmxKinematics, fk, ik
from sim.objects import OBJECTS, TRAINING_OBJECTS, get_object, grasp_height
from sim.robots import omx
from sim.tasks import make_task
from sim.tasks.pick_place import START_JITTER
from sim.world import SimWorld

PAPER = {  # name: (size mm, mass g, hardness) from the paper's object table
    "foam_ball": (40, 3, "high"), "softball": (66, 30, "very_low"), "table_tennis_ball": (40, 2, "very_high"),
    "eye_cream": (40, 24, "very_high"), "canele": (50, 86, "low"), "soccer_ball": (61, 21, "low"),
    "honey_bottle": (40, 79, "very_high"), "bell_pepper": (49, 15, "very_high"),
    "glue_jar": (45, 63, "medium"),
}


def test_fk_matches_the_mujoco_model_and_ik_inverts_it() -> None:
    world = SimWorld.omx()
    site = world.model.site("arm_follower_ee").id
    kin = OmxKinematics(base_pos=(0.0, 0.0, 0.0))
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(OMX_LIMITS[:, 0] * 0.6, OMX_LIMITS[:, 1] * 0.6)
        world.set_joint_positions("follower", np.r_[q, 0.0])
        p, pitch = kin.fk(q)
        np.testing.assert_allclose(p, world.data.site_xpos[site], atol=1e-9)
        back = ik(p, pitch)
        assert back is not None
        np.testing.assert_allclose(fk(back)[0], p, atol=1e-9)


def test_ik_refuses_unreachable_points() -> None:
    assert ik(np.array([0.6, 0.0, 0.1]), 0.0) is None  # beyond the 380 mm reach
    assert ik(np.array([0.2, 0.0, 0.05]), math.pi / 2) is not None


def test_objects_have_the_papers_sizes_masses_and_hardness() -> None:
    assert set(OBJECTS) == set(PAPER)
    assert set(TRAINING_OBJECTS) == {"foam_ball", "softball"}
    for name, (size, mass, hardness) in PAPER.items():
        o = get_object(name)
        assert (o.size_mm, o.mass_g, o.hardness) == (size, mass, hardness)
        scene = omx.build_scene()
        make_task("pick_place", object_name=name).build(scene)
        m = scene.spec.compile()
        assert m.body_subtreemass[m.body("object").id] == pytest.approx(mass * 1e-3, rel=1e-6)
        # the width the fingers close on: widest horizontal extent of the contact geoms near the grip height
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        ids = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("object").id and m.geom_contype[g]]
        lo = min(d.geom_xpos[g][0] - m.geom_rbound[g] for g in ids)
        hi = max(d.geom_xpos[g][0] + m.geom_rbound[g] for g in ids)
        assert hi - lo >= 0.9 * size * 1e-3, name


def test_inconsistent_shapes_are_compounds() -> None:
    for name in ("canele", "bell_pepper", "honey_bottle"):
        o = get_object(name)
        assert o.irregular and len(o.parts) >= 4, name


@pytest.mark.parametrize("name", list(PAPER))
def test_object_rests_on_the_table_in_the_pick_area(name: str) -> None:
    """Seeded start pose inside the pick area; the object stays put (no rolling away, no tipping)."""
    scene = omx.build_scene()
    task = make_task("pick_place", object_name=name)
    task.build(scene)
    world = SimWorld(scene)
    task.reset(world, seed=5)
    start = task.object_position(world)
    assert np.all(np.abs(start[:2] - task.pick_center) <= START_JITTER + 1e-4)
    world.step(800)
    end = task.object_position(world)
    assert np.linalg.norm(end[:2] - start[:2]) < 0.004, name
    assert abs(end[2] - start[2]) < 0.003, name
    assert task.stages(world) == {"pick": False, "move": False, "place": False, "failed": False}
    assert 0.0 < grasp_height(task.obj) < task.obj.height


@pytest.mark.parametrize("force", [2.0, 7.0])
def test_every_object_holds_across_the_operators_force_range(force: float) -> None:
    """The grasp rig (two cradling fingers, lift 10 cm, 2 m/s^2 sideways): no object slips or squeezes out at
    the finger forces the scripted operator ends up using (about 2.5-7 N per finger)."""
    from sim.tasks.grasp_rig import run_rig

    for name in PAPER:
        r = run_rig(get_object(name), force)
        assert r.lifted and r.held, f"{name} at {force} N: {r}"
