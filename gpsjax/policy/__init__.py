"""gpsjax.policy"""
