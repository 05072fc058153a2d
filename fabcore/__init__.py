"""Dependency-light core shared by every layer: the error tree and the scenario models.

Requires: pydantic (scenario) and the standard library only. Imported by bus, plant,
agents and the pure navigation code, so it must never import any of them.
"""
