"""gpsjax.rig"""
