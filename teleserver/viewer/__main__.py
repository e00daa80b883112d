"""`python -m teleserver.viewer`: the same as `teleserver view` (what `teleserver serve` spawns)."""

from teleserver.viewer.main import main

if __name__ == "__main__":
    raise SystemExit(main())
