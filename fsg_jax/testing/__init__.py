"""Test and benchmark helpers (not needed at run time)."""
