"""Tests of lie_registration/clouds/."""
