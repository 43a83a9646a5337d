"""`biact experiment unimanual`: the paper's unimanual pick-and-place experiment, end to end, in sim.

    record   50 demonstrations (25 foam ball, 25 softball) through the real recording path (record.py)
    train    lstm, biact-noforce and biact, three training seeds each (training.py)
    select   each variant's chunk execution chosen on validation seeds of the trained objects (protocol.py)
    test     every variant x training seed x object x 10 fresh seeds, in lockstep (trials.py)
    report   the paper's table with its own numbers beside ours, force and damage per cell (report.py), and
             the torque analysis (torque.py)

Every stage resumes from its ledger; cli.py wires them.
"""
