"""dronestab control service (see DESIGN.md)."""
