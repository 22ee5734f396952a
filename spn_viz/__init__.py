"""spn-viz: the app (CLI, rerun recordings, viser UI) over `core`."""
