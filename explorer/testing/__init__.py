"""Test and benchmark support: analytic scenes with exact ground truth."""
