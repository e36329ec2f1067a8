"""Tests of lie_registration/estimation/."""
