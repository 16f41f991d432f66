"""FastAPI service: REST API, auth, database models, storage and services."""
