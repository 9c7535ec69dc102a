"""Thin wrappers that insert a decorruptor into agents and environments without editing them."""
