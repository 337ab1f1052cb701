"""dronestab fusion service (see DESIGN.md)."""
