"""Tests for worker.imaging."""
