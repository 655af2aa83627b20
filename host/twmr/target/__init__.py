"""The firmware on its targets: one source list, the C-vs-twin check, PIL, the in-process core, flashing."""
