"""Helpers shared by the tests: scenes, reference scorers, checks."""
