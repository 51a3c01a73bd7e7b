"""Serving MOSAR policies over openpi's websocket protocol, and evaluating remote ones."""

from mosar.serve.remote import RemotePolicy
from mosar.serve.server import BadRequest, PolicyServer, parse_observation, policy_metadata

__all__ = ["BadRequest", "PolicyServer", "RemotePolicy", "parse_observation", "policy_metadata"]
