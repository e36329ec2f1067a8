"""Tests of lie_registration/mapping/."""
