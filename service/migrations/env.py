"""Alembic environment: runs against the engine handed in by ``service.store.db.upgrade``."""

from alembic import context

from service.store.models import Base

engine = context.config.attributes["connection_engine"]
with engine.begin() as connection:
    context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True)
    context.run_migrations()
