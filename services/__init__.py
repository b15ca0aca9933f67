"""auv-stack services: bridge, sensing, planner, actuation (and the simulated robot).

Every service is a package with the same file roles: ``__main__.py`` (entry point),
``service.py`` (the async shell), ``config.py`` (its typed settings) and one module per
concept. Shared code lives in :mod:`services.common`.
"""
