"""focusloop daemon and the shared contracts (protocol, FITS layout, window, model metadata)."""
