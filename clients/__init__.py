"""Operator-side programs: `teleclient`, the shim between a headset / glove (or a script) and the server."""
