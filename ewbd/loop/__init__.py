"""The control loop: one cycle (read -> update -> write), the clocks and the fixed-rate runner."""
