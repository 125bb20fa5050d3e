# The casog platform image: API (`casog serve`), workers (`casog worker`) and the replay viewer
# (`casog viewer`) all run from it; docker-compose.yml wires them to PostgreSQL and Redis.
FROM python:3.11-slim

# torch is pinned (constraints.txt). PyPI's Linux wheel of torch is a CUDA build of several GB; for a small
# CPU-only image pass PyTorch's CPU wheel index as a build argument: --build-arg TORCH_INDEX_URL=...
ARG TORCH_INDEX_URL=""
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 CASOG_DATA_DIR=/data

# g++: torch.compile (the cpu preset's compiled update) and casog/kernels (A-LIX's fused CPU shift) build
# C++ at run time.
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 g++ \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY constraints.txt ./
RUN pip install -c constraints.txt ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} torch
COPY pyproject.toml README.md alembic.ini ./
COPY casog casog
COPY backend backend
COPY migrations migrations
COPY frontend frontend
RUN pip install -c constraints.txt -e '.[server]'

RUN useradd --create-home --uid 1000 casog && mkdir -p /data && chown casog /data
USER casog
VOLUME /data
EXPOSE 8000 8081
# It binds every interface, so authentication is on (the service refuses CASOG_REQUIRE_AUTH=false there).
# Signing in: `docker logs <container>` shows the sign-in link (http://127.0.0.1:8000/ui/signin.html#token=...,
# for `-p 8000:8000`); its admin token is kept in /data/signin.token (`docker exec <container> cat
# /data/signin.token`). Or pass -e CASOG_ADMIN_TOKEN=<a secret of 32+ characters> and sign in with that.
# Reached by a name other than localhost? -e CASOG_ALLOWED_HOSTS=casog.lab.example closes the Host check
# to it (docs/api.md, Security).
ENV CASOG_REQUIRE_AUTH=true
CMD ["casog", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-viewer"]
