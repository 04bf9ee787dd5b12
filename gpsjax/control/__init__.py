"""gpsjax.control"""
