"""Pure computation: no sockets, clocks or printing.

``tube`` and ``tube_query`` (the virtual tube and its compiled query, shared by all),
``mission`` (what a mission is), ``path`` (planning its tube) and ``swarm`` (the law and
everything that flies it offline).
"""
