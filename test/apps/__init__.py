"""Tests of lie_registration/apps/."""
