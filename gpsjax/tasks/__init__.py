"""Tasks: each joins a rig to the learner by building a :class:`gpsjax.gps.Problem`.

``gpsjax.tasks.pouring``: the paper's pouring task on the simulated rig.
"""
