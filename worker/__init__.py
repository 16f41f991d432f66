"""The Celery worker: ``worker.celery_app`` and thin tasks over the app's job functions.

Start one with ``seagrass worker --queues cpu,train,inference`` (or
``celery -A worker.celery_app worker``).
"""
