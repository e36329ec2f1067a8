"""Tests of lie_registration/registration/."""
