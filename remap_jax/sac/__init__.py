"""Soft actor-critic: networks (tanh-squashed Gaussian actor, twin critics) and losses."""
