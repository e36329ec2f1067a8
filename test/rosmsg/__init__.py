"""Tests of lie_registration/rosmsg/."""
