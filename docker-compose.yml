# Lab-server deployment. For now only the backing services exist; the api and worker
# services are added with the service and worker issues.
services:
  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 10s
      timeout: 3s
      retries: 5
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: seagrass
      POSTGRES_PASSWORD: seagrass
      POSTGRES_DB: seagrass
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U seagrass"]
      interval: 10s
      timeout: 3s
      retries: 5
volumes:
  pgdata:
