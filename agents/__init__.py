"""Grasp generators that call env.step(grasp)."""
