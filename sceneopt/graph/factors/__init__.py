"""Mixture factors between a camera and an object pose (max-sum, max-mixture, robust Gaussian, hybrid)."""
