"""The bus: what every component talks through, and its two implementations.

``bus.protocol.MessageBus`` is the API components are typed against; ``bus.bridge.Bus`` (alias
``ZenohBus``) implements it over zenoh sessions (``bus.session``), ``bus.memory.MemoryBus`` in-process
(tests, fault injection). Shared by both: key names and typed keys (``bus.keys``), wire models
(``bus.messages``), samples (``bus.samples``), subscription queues and handler running
(``bus.streams``), key-expression matching (``bus.keyexpr``). ``bus.runtime`` runs a process.

Imports zenoh, pydantic and fabcore only: knows no agent and no blackboard.
"""
