# prefstudy: one image for the study server and the trainer workers.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 MUJOCO_GL=egl PIP_DISABLE_PIP_VERSION_CHECK=1
# Mesa's EGL: off-screen rendering on the CPU (a GPU host's NVIDIA runtime provides its own EGL)
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY trainer trainer
COPY server server
COPY prefstudy prefstudy
COPY migrations migrations
COPY web web
COPY examples examples
RUN pip install --no-cache-dir -e .
# the mount points exist in the image, owned by the user: named volumes start from them (root-owned otherwise)
RUN useradd --create-home prefstudy && mkdir -p /data/server /data/worker && chown -R prefstudy /data
USER prefstudy
EXPOSE 8000
CMD ["prefstudy", "serve", "--host", "0.0.0.0", "--port", "8000"]
