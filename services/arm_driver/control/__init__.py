"""The bilateral controller core: pure numpy, no Zenoh, no MuJoCo (unless model-based compensation is chosen).

Configs are found by robot name (common.robots: `common/robots/omx.toml` for OpenMANIPULATOR-X,
`common/robots/alpha.toml` for ALPHA-alpha), loaded with `load_robot_config("omx")` or
`load_robot_config(path)`; the format is documented in `control/config.py`, and `biact sim identify` rewrites
its identified terms (docs/identification.md). `compensation = "model"` in [robot] switches the RFOB and the
law to the robot's own MJCF (`sim/robots/<robot>.py: build_arm_only`): gravity + Coriolis from mj_rne,
J(theta) from mj_fullM, and a generalized-momentum RFOB; it imports mujoco, the parametric default does not.

API
    cfg = load_robot_config("omx")      # RobotConfig: .joints, .gains (a JointGains per joint), .array(name)
    ctl = PairController(cfg, dt=1e-3)  # the C tick (fast.py, _pairfast.c) when built, else the numpy one
    ctl.backend, ctl.backend_reason     # "c" | "numpy", and why; backend="numpy" / BIACT_CONTROLLER=numpy
    ctl.set_mode("teleop")              # MODES: idle teleop autonomous unilateral hold replay estop
    ctl.set_mode("autonomous", position_only=True)          # the executor for position-only policies
    ctl.set_reference(pos, vel, tau)    # predicted / recorded leader state (autonomous, replay)
    ctl.set_force_joints(["gripper"])   # only these joints on the 4ch law with a full reference, the others
                                        # on the position law (None: every joint, the paper's law)
    i_l, i_f = ctl.step(leader_pos, leader_cur, follower_pos, follower_cur, dt=None)
                                        # Goal_Current of both arms (A); views, valid until the next step
    ctl.leader.pos / .vel / .tau / .tau_dis / .tau_m / .i_cmd   # live estimate views (and ctl.follower)
    ctl.limiter                         # JointLimiter: enforce(pos, vel, desired_tau, dt), clip_current(i)
    ctl.reset()                         # forget the filters; the next step restarts them from rest

The loop around it (buses, chunk references, safety, recording, physics) is services.arm_driver.rig.

Units: rad, rad/s, N*m, A at the output shaft; the gripper in motor radians (SimBus and DynamixelBus agree).
Signs: tau (RFOB) is the reaction torque, the motor torque that balances the environment; in teleop the law
drives leader.tau + follower.tau -> 0 and leader.pos - follower.pos -> 0.
"""

from services.arm_driver.control.config import JointGains, RobotConfig, load_robot_config
from services.arm_driver.control.limits import JointLimiter
from services.arm_driver.control.pair import MODES, ArmEstimate, PairController

__all__ = ["MODES", "ArmEstimate", "JointGains", "JointLimiter", "PairController", "RobotConfig",
           "load_robot_config"]
