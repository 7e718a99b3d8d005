# Workers on the host's NVIDIA GPUs (needs the NVIDIA container toolkit): off-screen rendering (EGL) uses them, and
# so does training (`prefstudy worker --device auto`, the default, picks CUDA when the image's torch is a CUDA build).
services:
  worker:
    environment:
      NVIDIA_DRIVER_CAPABILITIES: all
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
