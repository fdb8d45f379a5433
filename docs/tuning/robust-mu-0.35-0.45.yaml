# ewbd tune: 2dof, objective itae, worst case over optimized mu 0.35, optimized mu 0.4, optimized mu 0.45
controller:
  kp: 0.00086435
  ki: 0.0024529
  kd: 7.0934e-05
  tf: 0.0038843
  setpoint_weight: 0.64938
  derivative_on: error
  anti_windup: none
