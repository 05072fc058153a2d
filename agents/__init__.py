"""Agents of the cell: orders, machines and robots, each its own asyncio process."""
