"""The scanlines service: the `scanlines` command line, the live pipeline and its sinks."""
