"""Tests of the project as a whole: linters, layout, packaging, public API, tools."""
