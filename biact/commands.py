"""The command table: every `biact` subcommand, the module that implements it, and its one-line help.

The CLI reads only this table to build `biact --help`, so listing the commands imports nothing heavy (no torch,
no mujoco). Each implementing module lives next to the code it runs and exposes:

    add_arguments(parser: argparse.ArgumentParser) -> None
    run(args: argparse.Namespace) -> int          # the exit status
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CommandSpec:
    path: tuple[str, ...]  # ("bench", "codec") for `biact bench codec`
    module: str  # dotted module exposing add_arguments() and run()
    help: str


COMMANDS: tuple[CommandSpec, ...] = (
    CommandSpec(("demo",), "biact.demo", "the whole loop in sim: teleop -> MCAP -> train -> serve -> autonomous runs"),
    CommandSpec(("sim", "teleop"), "biact.experiments.teleop", "scripted bilateral teleoperation in MuJoCo, in-process at 1 kHz"),
    CommandSpec(("sim", "collect"), "biact.experiments.collect", "scripted teleop episodes written to episode MCAP files (training data)"),
    CommandSpec(("sim", "identify"), "biact.experiments.identify", "identify J_n, friction and gravity in sim and derive gains"),
    CommandSpec(("sim", "self-collision"), "biact.experiments.self_collision", "where an arm touches itself in MuJoCo, and whether the config's keep-out keeps it out"),
    CommandSpec(("sim", "dxl-emulator"), "sim.dynamixel.cli", "DYNAMIXEL Protocol 2.0 XM430 emulator on a pseudo-terminal"),
    CommandSpec(("arm-driver",), "services.arm_driver.main", "the 1 kHz bilateral loop for one or more leader/follower pairs"),
    CommandSpec(("calibrate",), "services.arm_driver.calibrate", "interactive homing and direction calibration of a real arm"),
    CommandSpec(("camera",), "services.camera.main", "camera service: OpenCV capture or sim rendering, JPEG frames"),
    CommandSpec(("record",), "services.recorder.main", "recorder: one synchronized MCAP file per episode"),
    CommandSpec(("operator",), "services.operator.main", "episode control from keys or a foot pedal"),
    CommandSpec(("inspect",), "services.recorder.inspect", "check an episode MCAP: counts, rates, gaps, metadata"),
    CommandSpec(("viz",), "services.viz.main", "live Foxglove WebSocket server for a rig (joints, cameras, chunks, modes)"),
    CommandSpec(("replay",), "biact.replay", "publish a recorded episode over Zenoh at its recorded timing; --policy: open-loop check"),
    CommandSpec(("plot",), "services.recorder.plot", "torque, angle and current traces of an episode (PNG)"),
    CommandSpec(("train",), "policy_server.train", "train Bi-ACT or a baseline on recorded episodes"),
    CommandSpec(("serve",), "policy_server.server", "policy server: streams time-stamped action chunks over Zenoh"),
    CommandSpec(("export", "lerobot"), "policy_server.dataset.lerobot_export", "episode MCAP files -> a LeRobotDataset (v3.0: parquet + AV1/H.264 video)"),
    CommandSpec(("eval",), "biact.experiments.evaluate", "run a checkpoint autonomously in sim and score success by stage"),
    CommandSpec(("experiment", "unimanual"), "biact.experiments.unimanual.cli", "the paper's unimanual table: record 50 demos, train lstm/biact-noforce/biact, test on nine objects"),
    CommandSpec(("experiment", "bimanual"), "biact.experiments.bimanual.cli", "the paper's bimanual table on ALPHA-alpha: 5 demos per task, train biact/act-unilateral, 10 trials per seed"),
    CommandSpec(("experiment", "window"), "biact.experiments.window", "force-window map: success per gripper width error, position-only vs bilateral"),
    CommandSpec(("up",), "deploy.launcher", "start a host's services (or the loopback sim deployment) as child processes"),
    CommandSpec(("deploy", "units"), "deploy.units", "write systemd units for one host of a deployment file"),
    CommandSpec(("faults",), "biact.experiments.faults", "two hosts end to end, then every service killed mid-episode, the link cut and impaired, TLS/ACL probed: a table"),
    CommandSpec(("bench", "codec"), "benchmarks.bench_codec", "encode+decode time and wire bytes per message type"),
    CommandSpec(("bench", "zenoh"), "benchmarks.bench_zenoh", "state-block latency between two processes vs a raw Zenoh put"),
    CommandSpec(("bench", "loop"), "benchmarks.bench_loop", "the 1 kHz fixed-rate loop vs a bare sleep loop"),
    CommandSpec(("bench", "control"), "benchmarks.bench_control", "controller step cost and SimBus real-time factor"),
    CommandSpec(("bench", "dxl"), "benchmarks.bench_dxl", "DYNAMIXEL read+write cycle time against the emulator"),
    CommandSpec(("bench", "arm-driver"), "benchmarks.bench_arm_driver", "arm-driver loop with two sim pairs publishing vs a bare loop"),
    CommandSpec(("bench", "recorder"), "benchmarks.bench_recorder", "recorder at the paper's load and above, vs a bare MCAP writer"),
    CommandSpec(("bench", "policy"), "benchmarks.bench_policy", "inference latency and training samples/s per preset"),
    CommandSpec(("bench", "e2e"), "benchmarks.bench_e2e", "observation published -> chunk at the arm, minus model time"),
    CommandSpec(("bench", "stiffness"), "benchmarks.bench_stiffness", "the nine objects' stiffness at the OMX fingers vs the paper's hardness classes"),
    CommandSpec(("bench", "rfob"), "benchmarks.bench_rfob", "gripper RFOB vs true contact torque, ideal and realistic XM430 sensing"),
    CommandSpec(("bench", "render"), "benchmarks.bench_render", "camera image cost with the offscreen buffer at the model's size vs the image's"),
)

GROUP_HELP = {
    "sim": "simulation tools: teleop, collection to MCAP, identification, self-collision map, DYNAMIXEL emulator",
    "deploy": "deployment files: systemd units",
    "export": "episode MCAP files into other tools' formats: LeRobot",
    "bench": "benchmarks that print figures (never tests)",
    "experiment": "the paper's experiments in sim (the unimanual and bimanual tables, the force-window map)",
}
