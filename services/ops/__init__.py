"""Operator tools: `dronestab ctl` requests and the one-screen status."""
