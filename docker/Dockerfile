# The simulator as a container image: `docker build -f docker/Dockerfile .`
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/sitl
COPY . .
RUN pip install --no-cache-dir .
ENTRYPOINT ["sitl"]
CMD ["run"]
