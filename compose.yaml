# Registrar on one Docker host: the API, two workers, PostgreSQL, Redis and an Orthanc PACS.
#
#   export REGISTRAR_API_KEYS='hospital:<a key of 32 characters or more>'
#   export REGISTRAR_SECRET_KEY='<a long random string>'   # signs callbacks
#   export POSTGRES_PASSWORD='<a password>'
#   docker compose up -d
#
# One image serves every Registrar role (see the Dockerfile). The API and the workers share the `data`
# volume (uploads, artifacts, scratch, the numba kernel cache): on several hosts it must be a shared
# filesystem. The database is the source of truth; Redis only carries job ids. `migrate` applies the
# Alembic migrations once before the API and workers start. Nothing is published beyond the API's port
# and the DICOM port; Orthanc's web port is published on the host's loopback only.
name: registrar

x-registrar-env: &registrar-env
  REGISTRAR_DATABASE_URL: postgresql+psycopg://registrar:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/registrar
  REGISTRAR_BROKER_URL: redis://redis:6379/0
  REGISTRAR_DATA_DIR: /data
  REGISTRAR_API_KEYS: ${REGISTRAR_API_KEYS:?set REGISTRAR_API_KEYS (tenant:key,...)}
  REGISTRAR_SECRET_KEY: ${REGISTRAR_SECRET_KEY:?set REGISTRAR_SECRET_KEY}
  REGISTRAR_PACS_NODES: '[{"name": "orthanc", "tenants": ["hospital"], "dicomweb_url": "http://orthanc:8042/dicom-web", "ae_title": "ORTHANC", "host": "orthanc", "port": 4242}]'

services:
  migrate:
    image: registrar:latest
    build: .
    command: ["migrate"]
    environment: *registrar-env
    volumes:
      - data:/data
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    image: registrar:latest
    command: ["serve", "--no-worker"]
    environment:
      <<: *registrar-env
      REGISTRAR_HOST: 0.0.0.0
      REGISTRAR_PORT: "8000"
      REGISTRAR_DICOM_PORT: "11112"
      REGISTRAR_DICOM_HOST: 0.0.0.0
      REGISTRAR_DICOM_PEERS: ORTHANC:hospital
    ports:
      - "8000:8000"
      - "11112:11112"
    volumes:
      - data:/data
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    image: registrar:latest
    command: ["worker", "--concurrency", "1"]
    environment: *registrar-env
    volumes:
      - data:/data
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    deploy:
      replicas: 2
    # A job's hard time limit plus the warm-up: Celery finishes the task in hand before it exits.
    stop_grace_period: 60s
    healthcheck:
      disable: true
    restart: unless-stopped

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: registrar
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
      POSTGRES_DB: registrar
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U registrar -d registrar"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  orthanc:
    image: orthancteam/orthanc:latest
    environment:
      ORTHANC__NAME: ORTHANC
      ORTHANC__DICOM_AET: ORTHANC
      ORTHANC__DICOM_WEB__ENABLE: "true"
      ORTHANC__DICOM_MODALITIES: '{"registrar": ["REGISTRAR", "api", 11112]}'
      ORTHANC__AUTHENTICATION_ENABLED: "false"
    ports:
      - "127.0.0.1:8042:8042"
    volumes:
      - orthanc:/var/lib/orthanc/db
    restart: unless-stopped

volumes:
  data:
  postgres:
  orthanc:
