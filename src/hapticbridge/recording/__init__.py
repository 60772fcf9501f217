"""Recording internals: tick layout, shared-memory ring, MCAP writer, reader,
export and plots. The public face is ``hapticbridge.record``."""
