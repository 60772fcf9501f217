"""Transports: one module a URL scheme, found through ``base.REGISTRY``."""
from .base import REGISTRY, DeviceURL, Transport, known_schemes, parse_url, register, transport_class

__all__ = ["REGISTRY", "DeviceURL", "Transport", "known_schemes", "parse_url", "register", "transport_class"]
