"""The fleet server: FastAPI over the fleet registry, serving alpha_prior for new vehicles' logs.
``server.app.create_app`` builds it; ``vertiakd serve`` runs it under uvicorn."""
