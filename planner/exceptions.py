"""Errors a user can cause and catch (bad files, bad values)."""

from __future__ import annotations


class EllipsafeError(Exception):
    """Base of every error ellipsafe raises on bad user input."""


class SpecError(EllipsafeError):
    """A robot spec, URDF or scenario file is malformed; the message names the file and key."""
