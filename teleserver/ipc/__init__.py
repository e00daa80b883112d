"""Inter-process hand-over between the control process and its children (the simulator process)."""
