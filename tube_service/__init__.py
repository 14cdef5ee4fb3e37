"""The persistent virtual tube: geometry, local hulls, elastic reconstruction and its service."""
