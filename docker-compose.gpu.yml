# Workers on the host's NVIDIA GPUs (needs the NVIDIA container toolkit): off-screen rendering (EGL) uses them;
# the trainer itself runs on the CPU (it has no device option yet).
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
