"""The blackboard: a durable zenoh storage of ``fab/<site>/**`` (``server``, ``store``), its typed client
(``client``), and the same server in-process on any bus (``memory``)."""
