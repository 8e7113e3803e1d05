"""Pure coordination math: step functions of explicit state and parameters, no I/O, no clock."""
