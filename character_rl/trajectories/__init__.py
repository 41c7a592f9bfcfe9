"""Trajectories: what one is (schema), how one is made (drive, rollout, table) or read (read, fcd), as series."""
