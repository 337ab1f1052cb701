"""dronestab viewer service (see DESIGN.md)."""
