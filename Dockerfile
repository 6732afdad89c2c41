# One image for every service of the emulator; compose.yaml picks the service per container.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY hil ./hil
RUN pip install --no-cache-dir .
# Realtime by default: in containers there is no harness clock unless `hil run` drives them.
ENV HIL_CLOCK=realtime HIL_START=immediately HIL_MODE=client
ENTRYPOINT ["python", "-m"]
CMD ["hil", "--help"]
