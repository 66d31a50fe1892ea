# The ccert image of compose.yaml (build context: the repository root).
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
COPY . /src
RUN pip install /src \
    && useradd --system --create-home --home-dir /var/lib/ccert ccert
USER ccert
WORKDIR /var/lib/ccert
EXPOSE 8000 7447
CMD ["ccert", "serve", "--host", "0.0.0.0"]
