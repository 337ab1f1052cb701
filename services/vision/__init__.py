"""dronestab vision service (see DESIGN.md)."""
