"""`dronestab docs`: the parts of the documentation generated from the code (architecture picture, bus, options and
parameter tables of docs/services/*.md), so they are kept true by a test rather than by memory."""
