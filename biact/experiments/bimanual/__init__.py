"""`biact experiment bimanual`: the paper's bimanual experiments on ALPHA-alpha (put_cup_ball, egg_handling,
open_cap), end to end, in sim.

    record   5 demonstrations per task through the real recording path: `biact up` with the sim arm driver
             running both ALPHA-alpha pairs at 1 kHz, the scripted two-handed operator, four sim cameras and
             the recorder, one MCAP file per episode (record.py)
    train    `biact` (both arms' pos, vel, tau in and out) and `act-unilateral` (both arms' positions in and
             out, executed under position control: the ALOHA-style comparison), per training seed
             (biact.experiments.unimanual.training, the same runs)
    test     10 trials per task, variant and training seed on fresh seeds, in lockstep through the arm
             driver's rig and the policy server's observation path (trials.py)
    report   the paper's bimanual table with its numbers beside ours, egg forces and cap torques (report.py)

The protocol, the ledgers and the resumption are the unimanual experiment's (biact.experiments.unimanual);
cli.py runs the stages task by task and training seed by training seed, so a run cut short has whole rows.
"""
