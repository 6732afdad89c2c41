# One image for every service of the emulator; compose.yaml picks the service per container.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY hil ./hil
COPY examples ./examples
COPY scripts ./scripts
COPY docs ./docs
RUN pip install --no-cache-dir .
# Realtime by default: the services wait for the clock master's beacons (the `clock` service
# of compose.yaml, or `hil run`). The image also holds the harness (`python -m hil run`,
# `hil record`, `hil report`) and the examples (the reference device, examples/external_daq.py).
ENV HIL_CLOCK=realtime HIL_MODE=client
ENTRYPOINT ["python", "-m"]
CMD ["hil", "--help"]
