# The platform scaled out: PostgreSQL, Redis, MinIO (the object store), the API (pages included), any
# number of workers, and the replay viewer. They share no disk: blobs, job folders, checkpoints and models
# live in MinIO (CASOG_STORAGE_URL), so a worker may run on another machine (docs/api.md, "Multi-host
# deployment"). Configuration comes from the environment (or a .env file beside this one; see .env.example).
# Start:  CASOG_ADMIN_TOKEN=$(openssl rand -hex 32) MINIO_ROOT_PASSWORD=$(openssl rand -hex 16) \
#           docker compose up -d --scale worker=2
# Check the file:        docker compose config
x-casog: &casog
  build: .
  image: ${CASOG_IMAGE:-casog:latest}
  restart: unless-stopped
  environment: &casog-env
    CASOG_ENVIRONMENT: ${CASOG_ENVIRONMENT:-production}
    CASOG_REQUIRE_AUTH: "true"   # sign in at http://HOST:PORT/ui/signin.html with CASOG_ADMIN_TOKEN
    CASOG_ADMIN_TOKEN: ${CASOG_ADMIN_TOKEN:?set CASOG_ADMIN_TOKEN to a secret of at least 32 characters}
    # The names clients reach the API by (comma-separated); unset, a service bound to 0.0.0.0 answers to any.
    CASOG_ALLOWED_HOSTS: ${CASOG_ALLOWED_HOSTS:-}
    CASOG_DATABASE_URL: postgresql+psycopg://${POSTGRES_USER:-casog}:${POSTGRES_PASSWORD:-casog}@postgres:5432/${POSTGRES_DB:-casog}
    CASOG_QUEUE_URL: redis://redis:6379/0
    CASOG_DATA_DIR: /data   # this container's own: caches and scratch, nothing another one reads
    # Blobs, job folders (datasets, checkpoints, models, TensorBoard event files) and the viewer's key:
    CASOG_STORAGE_URL: s3://${CASOG_BUCKET:-casog}/casog
    AWS_ENDPOINT_URL: http://minio:9000
    AWS_ALLOW_HTTP: "true"   # MinIO inside this network; an https:// endpoint needs neither line
    AWS_REGION: ${AWS_REGION:-us-east-1}
    AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-casog}
    AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD to a secret of at least 8 characters}
    CASOG_VIEWER_UPSTREAM: http://viewer:8081
    CASOG_EVAL_EPISODES: ${CASOG_EVAL_EPISODES:-50}
    CASOG_TORQUE_THRESHOLD: ${CASOG_TORQUE_THRESHOLD:-0.8}

services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-casog}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-casog}
      POSTGRES_DB: ${POSTGRES_DB:-casog}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d $${POSTGRES_DB}"]
      interval: 5s
      timeout: 3s
      retries: 20

  redis:
    image: redis:7
    restart: unless-stopped
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  minio:
    # The S3-compatible object store. Its console (9001) and API (9000) stay inside this network; publish
    # 9000 (behind TLS) for workers on other machines.
    image: minio/minio:latest
    restart: unless-stopped
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-casog}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD to a secret of at least 8 characters}
    volumes:
      - miniodata:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 20

  minio-bucket:
    # One shot: the bucket the platform keeps its files in (an existing one is kept as it is).
    image: minio/mc:latest
    restart: "no"
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-casog}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD to a secret of at least 8 characters}
      CASOG_BUCKET: ${CASOG_BUCKET:-casog}
    entrypoint: ["/bin/sh", "-c", "mc alias set store http://minio:9000 \"$$MINIO_ROOT_USER\" \"$$MINIO_ROOT_PASSWORD\" && mc mb --ignore-existing \"store/$$CASOG_BUCKET\""]

  api:
    <<: *casog
    command: ["casog", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-viewer"]
    ports:
      - "${CASOG_PORT:-8000}:8000"
    volumes:
      - api-data:/data   # the API's own (sign-in link token, model cache); no other container mounts it
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
      minio-bucket:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 6

  worker:
    # Scale with `docker compose up --scale worker=N`; on GPU hosts give each worker one device. No volume:
    # it trains in its container's scratch folder and keeps what matters (checkpoints, the model) in MinIO,
    # so a worker killed here resumes there.
    <<: *casog
    command: ["casog", "worker"]
    depends_on:
      api:
        condition: service_healthy   # the API migrates the database on start
    healthcheck:
      test: ["CMD", "python", "-c", "import redis; redis.Redis.from_url('redis://redis:6379/0').ping()"]
      interval: 15s
      timeout: 5s
      retries: 3

  viewer:
    # The viser replay viewer. No published port: it is reached only through the API's /viewer/ proxy,
    # which checks the caller's ticket; the viewer refuses any request without the proxy's proof.
    <<: *casog
    command: ["casog", "viewer", "--host", "0.0.0.0", "--port", "8081"]
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      # It refuses whatever does not come from the proxy, so ask it to prove itself as the proxy does.
      test: ["CMD", "python", "-c", "import sys; from backend.settings import get_settings; from backend.viewer import identity as i; sys.exit(i.probe('http://127.0.0.1:8081', i.instance_key(get_settings())) != 'ours')"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 6

volumes:
  api-data:
  miniodata:
  pgdata:
  redisdata:
