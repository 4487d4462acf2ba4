# SteerPoser as containers: the eclipse/zenoh router and one container per service.
# Every service connects to the router (tcp/router:7447) as a Zenoh client; the event
# log keeps its WAL, Parquet files and DuckDB file on the `steerposer-data` volume,
# which the other services share for vectors, model cache and recordings.
#   docker compose up            # then: docker compose run --rm cli ask --user sammy "grab me a snack"
#
# The bus requires authentication here (docs/security.md, "Bus access"): `credentials`
# generates random passwords once into the `steerposer-secrets` volume; the router
# (zenoh/router.json5) refuses any session without them and lets only the `steerposer`
# user publish events. A read-only client uses user `viewer` and /secrets/viewer.password.
name: steerposer

# A service is healthy once its liveliness token is on the bus (`steerposer health NAME`),
# so `depends_on: condition: service_healthy` waits for the service, not its container.
x-health: &health
  interval: 30s
  timeout: 15s
  retries: 3
  start_period: 5m
  start_interval: 5s

# A robot's sim and planner carry its id (STEERPOSER_ROBOT_ID: their keys are under
# steerposer/robots/<id>/, and a second process claiming a taken id exits 1). The first
# robot's id is ${STEERPOSER_ROBOT_ID:-r1}; `docker compose --profile fleet up` adds a
# second robot (sim-2, planner-2) with id ${STEERPOSER_ROBOT2_ID:-r2} beside it.
x-service: &service
  build: .
  image: steerposer:latest
  restart: unless-stopped
  depends_on: [router]
  environment: &env
    STEERPOSER_ZENOH_ROUTER: tcp/router:7447
    STEERPOSER_DATA_DIR: /data
    RERUN_TELEMETRY_ENABLED: "false"
    # Bus authentication: the user every service and the CLI log in as, and its
    # generated password (a file, not a variable: variables show in `docker inspect`).
    STEERPOSER_ZENOH_USER: steerposer
    STEERPOSER_ZENOH_PASSWORD_FILE: /secrets/steerposer.password
  volumes:
    - steerposer-data:/data
    - steerposer-secrets:/secrets:ro

services:
  # Writes /secrets/credentials.txt (the router's dictionary) and /secrets/<user>.password
  # on first start; later starts keep them.
  credentials:
    image: steerposer:latest
    build: .
    restart: "no"
    command: ["python", "-m", "spine.router", "--make-credentials", "/secrets"]
    volumes:
      - steerposer-secrets:/secrets

  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    depends_on:
      credentials:
        condition: service_completed_successfully
    ports:
      - "127.0.0.1:7447:7447"
    # No REST plugin: its HTTP port would let anyone on the network put events without
    # logging in.
    command: ["-c", "/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/zenoh/router.json5:ro
      - steerposer-secrets:/secrets:ro

  event_log:
    <<: *service
    command: ["python", "-m", "event_log"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "event_log"]

  llm_steer:
    <<: *service
    depends_on:
      router: {condition: service_started}
      event_log: {condition: service_healthy}
    command: ["python", "-m", "services.llm_steer"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "llm_steer"]
      # a first start de-quantizes the model and trains the concept vectors
      start_period: 60m

  sim:
    <<: *service
    depends_on:
      router: {condition: service_started}
      event_log: {condition: service_healthy}
    environment:
      <<: *env
      STEERPOSER_ROBOT_ID: ${STEERPOSER_ROBOT_ID:-r1}
    command: ["python", "-m", "services.sim"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "sim"]

  calibrator:
    <<: *service
    depends_on:
      router: {condition: service_started}
      event_log: {condition: service_healthy}
      llm_steer: {condition: service_healthy}
    command: ["python", "-m", "services.calibrator"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "calibrator"]

  planner:
    <<: *service
    depends_on:
      router: {condition: service_started}
      event_log: {condition: service_healthy}
      llm_steer: {condition: service_healthy}
      sim: {condition: service_healthy}
    environment:
      <<: *env
      STEERPOSER_ROBOT_ID: ${STEERPOSER_ROBOT_ID:-r1}
    command: ["python", "-m", "services.planner"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "planner"]

  # The second robot of `--profile fleet`: the same images, another robot id.
  sim-2:
    <<: *service
    profiles: [fleet]
    depends_on:
      router: {condition: service_started}
      event_log: {condition: service_healthy}
    environment:
      <<: *env
      STEERPOSER_ROBOT_ID: ${STEERPOSER_ROBOT2_ID:-r2}
    command: ["python", "-m", "services.sim"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "sim", "--robot", "${STEERPOSER_ROBOT2_ID:-r2}"]

  planner-2:
    <<: *service
    profiles: [fleet]
    depends_on:
      router: {condition: service_started}
      event_log: {condition: service_healthy}
      llm_steer: {condition: service_healthy}
      sim-2: {condition: service_healthy}
    environment:
      <<: *env
      STEERPOSER_ROBOT_ID: ${STEERPOSER_ROBOT2_ID:-r2}
    command: ["python", "-m", "services.planner"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "planner", "--robot", "${STEERPOSER_ROBOT2_ID:-r2}"]

  # --- A second machine: its own router, joined to `router` as a mesh, and a robot
  # (planner + sim) that connects to it (`docker compose --profile mesh up`). On two
  # real machines, router2 and the robot run on the robot's machine and
  # STEERPOSER_ZENOH_ROUTER_PEERS names the main router's address there; the event log,
  # llm_steer and the calibrator stay behind `router`. docs/architecture.md, "Zenoh".
  # Its robot's id is ${STEERPOSER_REMOTE_ROBOT_ID:-r3}, so the mesh and fleet profiles
  # can run together (a second process claiming a taken id exits 1).
  router2:
    image: steerposer:latest
    build: .
    restart: unless-stopped
    profiles: [mesh]
    depends_on:
      credentials:
        condition: service_completed_successfully
      router:
        condition: service_started
    # A Python Zenoh session in router mode: it logs in to `router` as the services'
    # user (a password file; eclipse/zenoh takes passwords only inline in its config)
    # and admits only that user itself (zenoh/router-edge.json5).
    command: ["python", "-m", "spine.router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      STEERPOSER_ZENOH_ROUTER_PEERS: tcp/router:7447
      STEERPOSER_ZENOH_USER: steerposer
      STEERPOSER_ZENOH_PASSWORD_FILE: /secrets/steerposer.password
      STEERPOSER_ZENOH_ROUTER_CONFIG: /zenoh/router-edge.json5
      STEERPOSER_ZENOH_CREDENTIALS_FILE: /secrets/credentials-steerposer.txt
    volumes:
      - ./zenoh/router-edge.json5:/zenoh/router-edge.json5:ro
      - steerposer-secrets:/secrets:ro

  sim2:
    <<: *service
    profiles: [mesh]
    depends_on:
      router2: {condition: service_started}
      event_log: {condition: service_healthy}
    environment:
      <<: *env
      STEERPOSER_ZENOH_ROUTER: tcp/router2:7447
      STEERPOSER_ROBOT_ID: ${STEERPOSER_REMOTE_ROBOT_ID:-r3}
    command: ["python", "-m", "services.sim"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "sim", "--robot", "${STEERPOSER_REMOTE_ROBOT_ID:-r3}"]

  planner2:
    <<: *service
    profiles: [mesh]
    depends_on:
      router2: {condition: service_started}
      event_log: {condition: service_healthy}
      llm_steer: {condition: service_healthy}
      sim2: {condition: service_healthy}
    environment:
      <<: *env
      STEERPOSER_ZENOH_ROUTER: tcp/router2:7447
      STEERPOSER_ROBOT_ID: ${STEERPOSER_REMOTE_ROBOT_ID:-r3}
    command: ["python", "-m", "services.planner"]
    healthcheck:
      <<: *health
      test: ["CMD", "steerposer", "health", "planner", "--robot", "${STEERPOSER_REMOTE_ROBOT_ID:-r3}"]

  # The CLI, for `docker compose run --rm cli <verb> ...`
  cli:
    <<: *service
    restart: "no"
    profiles: [cli]
    entrypoint: ["steerposer"]
    command: ["status"]

volumes:
  steerposer-data:
  steerposer-secrets:
