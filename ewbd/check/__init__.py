"""`ewbd check`: is this PC ready to run the loop? Each check is one class (``base.Check``: a name
and ``run() -> Result``), one module per group: host (real-time limits, CPU setup), timing (wake-up,
tick cost, rate margin), can (interface, driver board), files (config, logs), service (control
socket); command.py declares the list and the command line. The checks never change the rig.
"""
