"""The zenoh bus: sessions and config, key names, message models, the zenoh<->asyncio bridge.

Imports zenoh, pydantic and fabcore only: knows no agent and no blackboard.
"""
