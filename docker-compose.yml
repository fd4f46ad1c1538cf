# FoldLoop on more than one machine: PostgreSQL for the store, MinIO for blobs, and the
# FoldLoop processes wired to them by the same FOLDLOOP_* variables the code reads.
# Secrets come from the environment (or an .env file beside this one); none are committed:
#   POSTGRES_PASSWORD, MINIO_ROOT_USER, MINIO_ROOT_PASSWORD, FOLDLOOP_SECRET_KEY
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

  migrate:
    build: .
    command: foldloop db upgrade
    environment: *foldloop-env
    depends_on:
      postgres: {condition: service_healthy}

  web:
    build: .
    command: foldloop web --host 0.0.0.0 --port 5000
    environment:
      <<: *foldloop-env
      FOLDLOOP_SECRET_KEY: ${FOLDLOOP_SECRET_KEY:?set FOLDLOOP_SECRET_KEY}
    ports: ["5000:5000"]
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
    depends_on:
      migrate: {condition: service_completed_successfully}
      minio: {condition: service_started}

volumes:
  postgres-data:
  minio-data:
  learner-state:
