"""What force does to the nine objects (issue 13, "consequences of force"), on real MuJoCo with the real
controller and the arm driver's own tick:

- hardness holds in the contact: the stiffness the OMX fingers feel orders the objects as the paper's classes;
- a position grip closed 3 mm inside a hard object's width breaks it, and the same commanded grip crushes a
  larger soft object, while the bilateral law holding the learned torque does neither;
- a sloshing liquid lags its container and settles;
- bad object definitions are refused with the field named.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.object_spec import HARDNESS_CLASSES, Damage, Liquid, ObjectSpec, Part
from sim.objects import OBJECTS, get_object


def test_object_values_are_ordered_by_class_and_stable_at_one_millisecond() -> None:
    by_class: dict[str, list[float]] = {}
    for o in OBJECTS.values():
        by_class.setdefault(o.hardness, []).append(o.stiffness_n_per_m)
        solref, solimp = o.contact_parameters(1e-3)
        k_eff, d0 = -solref[0] / solimp[1] ** 2, solimp[0]
        assert math.sqrt(k_eff * d0) <= 1.0 / (2e-3) + 1e-6, o.name  # the contact mode fits the step
        assert 0.9 <= d0 <= 0.99 and solimp[1] == pytest.approx(0.9999), o.name
    for lo, hi in zip(HARDNESS_CLASSES, HARDNESS_CLASSES[1:], strict=False):
        assert max(by_class[lo]) < min(by_class[hi]), (lo, hi, by_class)
    # foam grips, plastic and glass slip
    foams = [get_object(n).friction for n in ("softball", "soccer_ball", "foam_ball")]
    slick = [get_object(n).friction
             for n in ("table_tennis_ball", "eye_cream", "honey_bottle", "bell_pepper")]
    assert min(foams) > max(slick)


def test_bad_object_definitions_name_the_field() -> None:
    ball = (Part("sphere", (0.02,), (0, 0, 0.02), 1.0),)
    ok = dict(name="x", size_mm=40, mass_g=10, hardness="low", trained=False, parts=ball,
              stiffness_n_per_m=1e3, friction=0.5)
    ObjectSpec(**ok)
    for field, value, match in (("hardness", "squishy", "hardness"), ("friction", -1.0, "friction"),
                                ("size_mm", 90, "size_mm"), ("stiffness_n_per_m", 0.0, "stiffness_n_per_m")):
        with pytest.raises(ValueError, match=match):
            ObjectSpec(**{**ok, field: value})
    with pytest.raises(ValueError, match="sum to 1"):
        ObjectSpec(**{**ok, "parts": (Part("sphere", (0.02,), (0, 0, 0.02), 0.5),)})
    with pytest.raises(ValueError, match="crush_strain"):
        Damage(crush_strain=1.5)
    with pytest.raises(ValueError, match="part kind"):
        Part("torus", (0.02,), (0, 0, 0), 1.0)
    with pytest.raises(ValueError, match="liquid.part"):
        ObjectSpec(**{**ok, "liquid": Liquid(part=3, viscosity_pa_s=1.0, density_kg_m3=1000.0)})


def test_stiffness_at_the_fingers_orders_the_nine_objects_as_the_papers_classes() -> None:
    """Each object squeezed by the OMX follower's own gripper (current mode, slow torque ramp): finger force
    against finger travel, 2-6 N. Every object of a harder class is stiffer than every object of a softer
    one, the table-tennis ball included; and the contact itself holds the documented stiffness."""
    from sim.tasks.squeeze import measure_stiffness

    felt: dict[str, list[float]] = {}
    for name, o in OBJECTS.items():
        r = measure_stiffness(name)
        felt.setdefault(o.hardness, []).append(r.stiffness_n_per_m)
        assert r.damage == "", f"{name}: a 2-6 N squeeze must not damage it ({r})"
        assert 0.5 * o.stiffness_n_per_m < r.contact_stiffness_n_per_m < 2.0 * o.stiffness_n_per_m, (name, r)
    for lo, hi in zip(HARDNESS_CLASSES, HARDNESS_CLASSES[1:], strict=False):
        assert max(felt[lo]) < min(felt[hi]), (lo, hi, felt)


# ------------------------------------------------------------------------------------------ damage


@pytest.fixture(scope="module")
def demos():  # noqa: ANN201
    """Scripted teleop demonstrations of the hard and the soft object, and the torque learned on the foam
    ball (a trained object of high hardness: the larger of the two learned squeezes)."""
    from biact.experiments.evaluate import teleop_episode
    from biact.experiments.window import ARM, held_torque

    out = {}
    for name in ("table_tennis_ball", "canele", "foam_ball"):
        ep, stages = teleop_episode("pick_place", name, 2000, ARM)
        assert all(stages[k] for k in ("pick", "move", "place")), (name, ep.meta["failure"])
        assert ep.meta["physics"]["damage"] == "", name
        out[name] = ep
    out["learned_torque"] = held_torque(out["foam_ball"])
    return out


def _replay(name: str, episode, pos_only: bool):  # noqa: ANN001, ANN202
    from biact.experiments.evaluate import EvalRig, ReplayPolicy
    from biact.experiments.window import ARM

    rig = EvalRig("pick_place", name, ARM)
    try:
        return rig.run_episode(ReplayPolicy(episode, ARM, pos_only=pos_only), 2000, label="grip",
                               max_s=episode.duration_s + 1.0)
    finally:
        rig.close()


def test_a_position_grip_inside_the_width_breaks_a_hard_object_and_crushes_a_larger_soft_one(demos) -> None:  # noqa: ANN001
    from biact.experiments.window import hold_gripper_at, touch_angle
    from sim.operators.pick_place import GRIPPER_M_PER_RAD

    # the grip a position policy learned: 3 mm inside the table-tennis ball's width (1.5 mm per finger)
    angle = touch_angle(demos["table_tennis_ball"]) - 0.5 * 3e-3 / GRIPPER_M_PER_RAD
    hard = _replay("table_tennis_ball", hold_gripper_at(demos["table_tennis_ball"], angle), pos_only=True)
    assert not hard.success and hard.failure.startswith("broken"), hard.failure
    assert hard.physics["damage"] == "broken"
    assert hard.physics["peak_grip_force_n"] > get_object("table_tennis_ball").damage.break_force_n
    soft = _replay("canele", hold_gripper_at(demos["canele"], angle), pos_only=True)
    assert not soft.success and soft.failure.startswith("crushed"), soft.failure
    assert soft.physics["peak_strain"] > get_object("canele").damage.crush_strain


def test_the_bilateral_law_holding_the_learned_torque_breaks_and_crushes_nothing(demos) -> None:  # noqa: ANN001
    """The same 3 mm-inside angle on each object, now with the squeeze learned on the foam ball: the force
    term bounds the grip, the object survives and the task succeeds."""
    from biact.experiments.window import hold_gripper_at, touch_angle
    from sim.operators.pick_place import GRIPPER_M_PER_RAD

    tau = demos["learned_torque"]
    assert 0.05 < tau < 0.5
    for name in ("table_tennis_ball", "canele"):
        angle = touch_angle(demos[name]) - 0.5 * 3e-3 / GRIPPER_M_PER_RAD
        r = _replay(name, hold_gripper_at(demos[name], angle, torque=tau), pos_only=False)
        assert r.success, f"{name}: {r.failure} {r.physics}"
        assert r.physics["damage"] == "" and r.physics["held_s"] > 1.0, (name, r.physics)


# ------------------------------------------------------------------------------------------ liquid


def test_the_liquid_lags_its_container_and_settles() -> None:
    """Push the honey bottle across the table for 80 ms: its sloshing mass swings back relative to the
    bottle, then comes to rest (heavily damped: honey does not ring)."""
    from sim.robots import omx
    from sim.tasks import make_task
    from sim.world import SimWorld

    obj = get_object("honey_bottle")
    assert obj.liquid is not None
    w, share, zeta = obj.liquid.mode(obj.parts[obj.liquid.part])
    assert 25 < w < 60 and 0.1 < share < 0.5 and 0.5 < zeta <= 1.0  # a few Hz, a quarter of the honey
    scene = omx.build_scene()
    task = make_task("pick_place", object_name="honey_bottle")
    task.build(scene)
    world = SimWorld(scene, sensing="ideal")
    task.reset(world, seed=0)
    m, d = world.model, world.data
    qx = m.jnt_qposadr[m.joint("object_slosh_x").id]
    qy = m.jnt_qposadr[m.joint("object_slosh_y").id]
    body = m.body("object").id
    swing = []
    for k in range(600):
        d.xfrc_applied[body, :3] = [1.5, 0.0, 0.0] if k < 80 else 0.0
        world.step()
        swing.append(math.hypot(d.qpos[qx], d.qpos[qy]))
    swing = np.asarray(swing)
    assert swing[:120].max() > 2e-4, "the liquid must lag the push by a fraction of a millimetre or more"
    assert swing[-50:].max() < 0.2 * swing.max(), "and settle once the bottle stops"
