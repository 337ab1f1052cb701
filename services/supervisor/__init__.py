"""dronestab supervisor service (see DESIGN.md)."""
