"""Learning side: the pick-and-place task, scripted demonstrations, ACT / Haptic-ACT training, evaluation and the
policy worker. Empty until the Haptic-ACT issue lands."""
