"""dronestab fusion: the EKF that fuses navdata with visual poses, compensates their delays and predicts 0.2 s ahead.

The estimator is a library with no bus (STYLE.md): `core.FusionCore` takes typed messages and returns
`FusionState`; `service.py` is the thin bus wrapper (`dronestab fusion`). Inside:

- `config.py`   every tunable (unit, range, source), `FusionConfig`, TOML load/write;
- `model.py`    the closed-loop process model (tum_ardrone's, in SI), discretised, with its analytic Jacobian;
- `ekf.py`      the joint 20-state EKF and the per-measurement logic (yaw offset and jumps, floor steps, the gate,
                vision lost / re-acquired, map alignment);
- `buffer.py`   delay compensation (per-sensor buffers keyed by sample time, rewind and replay) and the output
                predictor, as PX4 EKF2;
- `scale.py`    tum_ardrone's maximum-likelihood map-scale estimator;
- `identify.py` least-squares identification of the model constants from a log (`dronestab fusion identify`);
- `resume.py`   the note a killed process leaves its successor (the estimate and its frame);
- `simdata.py`  fusion inputs and ground truth from the simulator, in process (tests, bench);
- `bench.py`    timings of the hot paths.
"""
