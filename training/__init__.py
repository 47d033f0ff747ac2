"""Maintainer tools: trainers, evaluation and their YAML configs (not imported by physlit_aug)."""
