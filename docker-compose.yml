# FoldLoop on more than one machine: PostgreSQL for the store, MinIO for blobs, and the
# FoldLoop processes wired to them by the same FOLDLOOP_* variables the code reads.
# Secrets come from the environment (or an .env file beside this one); none are committed:
#   POSTGRES_PASSWORD, MINIO_ROOT_USER, MINIO_ROOT_PASSWORD, FOLDLOOP_SECRET_KEY
# Every long-running service comes back after a crash or a reboot (restart: unless-stopped);
# the one-shot migration does not run again once it has succeeded.
x-foldloop-env: &foldloop-env
  FOLDLOOP_DATABASE_URL: postgresql://foldloop:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/foldloop
  FOLDLOOP_BLOB_BACKEND: s3
  FOLDLOOP_S3_ENDPOINT_URL: http://minio:9000
  FOLDLOOP_S3_BUCKET: foldloop
  FOLDLOOP_S3_ACCESS_KEY_ID: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER}
  FOLDLOOP_S3_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: foldloop
      POSTGRES_DB: foldloop
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes: [postgres-data:/var/lib/postgresql/data]
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "foldloop"]
      interval: 5s
      retries: 10

  minio:
    image: minio/minio
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD}
    volumes: [minio-data:/data]
    ports: ["9001:9001"]
    restart: unless-stopped

  migrate:
    build: .
    command: foldloop db upgrade
    environment: *foldloop-env
    restart: on-failure  # e.g. the database not accepting connections yet; done once it succeeds
    depends_on:
      postgres: {condition: service_healthy}

  # the web app and, beside it in the same process, the 3D view (viser) the annotation page
  # embeds from the same host on its own port: both ports are published, on the same numbers
  # inside and out (the page builds the 3D view's address from the port viser listens on)
  web:
    build: .
    command: foldloop web --host 0.0.0.0 --port 5000 --viser-port 8080
    environment:
      <<: *foldloop-env
      FOLDLOOP_SECRET_KEY: ${FOLDLOOP_SECRET_KEY:?set FOLDLOOP_SECRET_KEY}
    ports: ["5000:5000", "8080:8080"]
    restart: unless-stopped
    depends_on:
      migrate: {condition: service_completed_successfully}
      minio: {condition: service_started}

  # simulator workers: as many as the machine has cores for (docker compose up --scale worker=4);
  # each names itself after its container, claims episodes of running rounds and logs every step
  worker:
    build: .
    command: foldloop worker --backend sim
    environment: *foldloop-env
    stop_grace_period: 60s  # SIGTERM finishes the step in flight and gives the episode back
    restart: unless-stopped  # a crashed worker's claimed episode is requeued when its heartbeat goes stale
    depends_on:
      migrate: {condition: service_completed_successfully}
      minio: {condition: service_started}

  # one learner per garment category: fine-tunes on new annotations and publishes checkpoints;
  # its resumable training state survives restarts in a volume
  learner:
    build: .
    command: foldloop learner --category long_sleeve
    environment: *foldloop-env
    volumes: [learner-state:/srv/foldloop/var/learner]
    stop_grace_period: 60s
    restart: unless-stopped  # resumes from its training state in the volume
    depends_on:
      migrate: {condition: service_completed_successfully}
      minio: {condition: service_started}

volumes:
  postgres-data:
  minio-data:
  learner-state:
