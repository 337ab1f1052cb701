"""dronestab control service (DESIGN.md): the paper's four PID controllers on fusion's predicted state.

Modules: `config` (every tunable, with unit, range and source), `pid` (one axis: D on the estimated rate,
anti-windup), `behaviours` (the modes as small classes run from a queue: hold, goto, land, the map-initialisation
manoeuvre), `safety` (stale state, covariance, vision lost, battery, geofence, emergency), `controller` (the hold
law and the pure core tying them together), `service` (the bus: `dronestab control`), `tune` (python-control
analysis: `dronestab tune`).
"""
