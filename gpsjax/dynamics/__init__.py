"""gpsjax.dynamics"""
