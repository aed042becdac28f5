"""Experiment drivers (issue #9): `sim_claims.py` runs them, `report.py` summarises them."""
