"""Training scripts (``flowdec train-codec``, ``flowdec train-flow``, ...) and their data."""
