"""Shared JAX numerics with no model in them: log-space constants, small linear algebra, flat random
draws and Gauss-Hermite rules. Every layer (models, inference, evaluation) may import it; it imports
no other navsds package."""
