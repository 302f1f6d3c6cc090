# One image for every rc-hil service; docker-compose.yml picks the subcommand per container.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /app
COPY pyproject.toml README.md requirements.lock ./
COPY protocols ./protocols
COPY plant_emulator ./plant_emulator
COPY services ./services
# The locked versions, the same as .ci/run and the README install (requirements.lock).
RUN pip install --no-compile -c requirements.lock . && useradd --create-home --uid 1000 rchil && mkdir -p /runs && chown rchil /runs
USER rchil

ENTRYPOINT ["rc-hil"]
CMD ["--help"]
