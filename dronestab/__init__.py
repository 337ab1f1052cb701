"""dronestab: camera-based localisation and stabilisation of a Parrot AR.Drone 2.0 (Skoda & Bartak 2015)."""

__version__ = "0.1.0"
