# One image for both sites; compose.yaml runs it twice (surgery, operation) with the link token from the env.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# hidapi's wheel links libusb/libudev at import; OpenCV headless needs libgomp for some filters.
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libudev1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/telecath
COPY pyproject.toml README.md ./
COPY app ./app
COPY calibration ./calibration
RUN pip install .
RUN useradd --system --uid 10001 telecath && mkdir -p /data /broker && chown telecath /data /broker
USER telecath
EXPOSE 8700 8800
ENTRYPOINT ["telecath"]
CMD ["--help"]
