"""Baseline WSP controllers (none, MSG1, fuzzy PI, oracle) over one controller interface."""
