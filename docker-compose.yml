# PostgreSQL, the study server and trainer workers. Secrets come from the environment and have no defaults:
#   export POSTGRES_PASSWORD=... PREFSTUDY_SECRET_KEY=... PREFSTUDY_ADMIN_TOKEN=... PREFSTUDY_WORKER_TOKEN=...
#   docker compose up -d --scale worker=4
# On a GPU host add the override: docker compose -f docker-compose.yml -f docker-compose.gpu.yml up -d
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: prefstudy
      POSTGRES_DB: prefstudy
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefstudy -d prefstudy"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  server:
    build: .
    # `prefstudy serve` runs the migrations (alembic upgrade head) before it starts serving
    command: ["prefstudy", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      PREFSTUDY_ENVIRONMENT: production
      PREFSTUDY_DATABASE_URL: postgresql+psycopg://prefstudy:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@db:5432/prefstudy
      PREFSTUDY_DATA_DIR: /data/server
      PREFSTUDY_SECRET_KEY: ${PREFSTUDY_SECRET_KEY:?set PREFSTUDY_SECRET_KEY}
      PREFSTUDY_ADMIN_TOKEN: ${PREFSTUDY_ADMIN_TOKEN:?set PREFSTUDY_ADMIN_TOKEN}
      PREFSTUDY_WORKER_TOKEN: ${PREFSTUDY_WORKER_TOKEN:?set PREFSTUDY_WORKER_TOKEN}
      PREFSTUDY_COOKIE_SECURE: "true"
      # the https://host[:port] participants open (the proxy's address): browser writes from elsewhere are refused
      PREFSTUDY_PUBLIC_ORIGIN: ${PREFSTUDY_PUBLIC_ORIGIN:-}
    volumes:
      - clips:/data/server
    ports:
      - "8000:8000"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "python -c \"import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')\""]
      interval: 10s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  worker:
    build: .
    # scales with --scale worker=N; workers share /data/worker so one can resume another's run from its checkpoint
    command: ["prefstudy", "worker", "--server", "http://server:8000", "--data-dir", "/data/worker"]
    environment:
      PREFSTUDY_WORKER_TOKEN: ${PREFSTUDY_WORKER_TOKEN:?set PREFSTUDY_WORKER_TOKEN}
      MUJOCO_GL: egl
    volumes:
      - checkpoints:/data/worker
    depends_on:
      server:
        condition: service_healthy
    restart: unless-stopped

volumes:
  pgdata:
  clips:
  checkpoints:
