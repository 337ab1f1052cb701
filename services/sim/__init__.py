"""dronestab sim service (see DESIGN.md)."""
