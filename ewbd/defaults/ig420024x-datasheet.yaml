# IG-420024X 24:1 brushed gear motor (the reference EWB's motor), at its gearbox output.
# Points read from the manufacturer's figures as the reference design and issue 15 quote
# them: rated 0.98 N m at 248 rpm, 41.3 W electrical input, at 12 V; the no-load speed at
# 12 V "about 733 rad/s" at the motor (reference section 3), i.e. 291.7 rpm at the output.
# Stall torque and stall current are not published: `ewbd motor-curve` draws the stall
# (and no-load) point the model implies, marked as such.
name: IG-420024X
voltage_v: 12.0
gear_ratio: 24.0
points:
  - label: rated
    torque_nm: 0.98
    speed_rpm: 248.0
    input_power_w: 41.3
  - label: no-load
    torque_nm: 0.0
    speed_rpm: 291.7
