"""Breadcrumb relays: store-and-forward of the handover (docs/relay.md)."""
