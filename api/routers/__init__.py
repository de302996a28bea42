"""Feature routers of the planning API (each carries its own ``/v1`` prefix)."""
