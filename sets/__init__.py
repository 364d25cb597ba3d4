"""sets: polytopes and invariant sets (pure math: no control, no I/O)."""
