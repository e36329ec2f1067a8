"""Tests of lie_registration/ros/."""
