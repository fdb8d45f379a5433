"""`ewbd campaign PLAN.yaml`: run a test plan's cases against limits, unattended, and write JUnit
XML, a self-contained HTML report and a JSON record into one directory per campaign.

The rule: the campaign judges and reports, it runs nothing of the loop itself. Every case is an
`ewbd run` (sim, vcan, socketcan) or a client session with a running `ewbd serve` (--socket) in
its own process; the measurements are the step metrics (ewbd/metrics.py) of the case's MCAP as
`ewbd report` computes them. Modules: plan (the schema), expand (its cases as case runs), cases
(a case run and its result), run_mode / socket_mode (the runners), judge (limits), regression (a
baseline), record (the JSON record, a resume's source), junit, html, progress, execute (the order
of work), command (the command line and everything refused before the first case).
"""
