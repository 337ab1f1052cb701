"""dronestab services: link, vision, fusion, control, sim, viewer, supervisor (one folder each)."""
