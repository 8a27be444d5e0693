# ellipsafe browser demo. Build: docker build -t ellipsafe .
# Run:   docker run --rm --init -p 8080:8080 ellipsafe   then open http://localhost:8080
# (README.md, section Docker: the demo has no authentication; --init forwards docker stop)
FROM python:3.11-slim

# The wheel carries robots/ and static_scenarios/ itself (planner/_data); ELLIPSAFE_ROOT points at
# the copies below so that a folder mounted over one of them replaces it (README, Docker: Data).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    ELLIPSAFE_ROOT=/opt/ellipsafe

RUN groupadd --gid 10001 ellipsafe \
    && useradd --create-home --uid 10001 --gid 10001 ellipsafe
WORKDIR /opt/ellipsafe

COPY pyproject.toml README.md ./
COPY planner ./planner
COPY app ./app
COPY robots ./robots
COPY static_scenarios ./static_scenarios
RUN pip install --no-cache-dir .

# numeric, so that the host (and Kubernetes runAsNonRoot) can tell it is not root
USER 10001:10001
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080', timeout=4)"]
CMD ["ellipsafe", "serve", "--host", "0.0.0.0", "--port", "8080"]
