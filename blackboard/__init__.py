"""The blackboard: a durable zenoh storage of ``fab/<site>/**`` and its typed client."""
