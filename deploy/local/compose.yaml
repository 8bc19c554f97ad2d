# Two replicas behind nginx on one machine (CPU rendering with Mesa llvmpipe):
#   docker compose -f deploy/local/compose.yaml up --build
#   open http://127.0.0.1:8080/
services:
  voxlight-0: &replica
    build: { context: ../.., dockerfile: deploy/Dockerfile }
    environment:
      VOXLIGHT_QUEUE_SIZE: "8"
      VOXLIGHT_API_KEY: ${VOXLIGHT_API_KEY:-}
    volumes: [voxlight-data:/data]
  voxlight-1: *replica
  lb:
    image: nginx:1.27-alpine
    volumes: ["../nginx.conf:/etc/nginx/conf.d/default.conf:ro"]
    ports: ["127.0.0.1:8080:8080"]
    depends_on: [voxlight-0, voxlight-1]
volumes:
  voxlight-data: {}
