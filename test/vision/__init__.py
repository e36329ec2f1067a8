"""Tests of lie_registration/vision/."""
