"""Operator tools for a running lab: bus introspection (topics, echo, hz), trials and teleop."""
