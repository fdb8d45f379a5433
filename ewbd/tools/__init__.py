"""The offline tools: no control loop, no wall clock; they read configs and logs and run the
simulation engine (``ewbd.engine``) and the metric functions (``ewbd.metrics``): sizing
(design), report and comparison, replay, tuning and robustness, identification and the
motor curve, the Foxglove layout generator, the --plot plumbing."""
