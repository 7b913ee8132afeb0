"""``mysim_peghole``: a backend from another distribution, for tests/test_registry_plugin.py."""
