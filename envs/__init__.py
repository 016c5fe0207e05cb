"""Pure-JAX environments with a functional, vmappable API (see envs.core)."""
