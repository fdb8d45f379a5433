# ewbd tune: 2dof, objective itae, worst case over optimized mu 0.35, optimized mu 0.4, optimized mu 0.45
controller:
  kp: 0.0008754
  ki: 0.002711
  kd: 7.249e-05
  tf: 0.005248
  setpoint_weight: 0.6302
  derivative_on: error
  anti_windup: none
