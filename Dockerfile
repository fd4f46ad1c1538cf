# One image for every FoldLoop process; docker-compose.yml picks the command.
FROM python:3.11-slim
WORKDIR /opt/foldloop
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libgomp1 && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml README.md ./
COPY foldloop foldloop
COPY store store
COPY policy policy
COPY robot_worker robot_worker
COPY learner learner
COPY app app
COPY export export
COPY migrations migrations
COPY templates templates
# editable: templates/, app/static and the Alembic versions are used in place, beside the code
RUN pip install --no-cache-dir -e .
# state lives in the database and the blob store; var/ only holds local defaults
WORKDIR /srv/foldloop
ENTRYPOINT []
