# SteerPoser as containers: the eclipse/zenoh router and one container per service.
# Every service connects to the router (tcp/router:7447) as a Zenoh client; the event
# log keeps its WAL, Parquet files and DuckDB file on the `steerposer-data` volume,
# which the other services share for vectors, model cache and recordings.
#   docker compose up            # then: docker compose run --rm cli ask --user sammy "grab me a snack"
name: steerposer

x-service: &service
  build: .
  image: steerposer:latest
  restart: unless-stopped
  depends_on: [router]
  environment: &env
    STEERPOSER_ZENOH_ROUTER: tcp/router:7447
    STEERPOSER_DATA_DIR: /data
    RERUN_TELEMETRY_ENABLED: "false"
    # Bus authentication (Zenoh user/password): set both in .env to require it;
    # the router reads the same pair from zenoh/router.json5's credentials file.
    STEERPOSER_ZENOH_USER: ${STEERPOSER_ZENOH_USER:-}
    STEERPOSER_ZENOH_PASSWORD: ${STEERPOSER_ZENOH_PASSWORD:-}
  volumes:
    - steerposer-data:/data

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "127.0.0.1:7447:7447"
    command: ["--cfg", "mode:\"router\"", "--cfg", "scouting/multicast/enabled:false",
              "--cfg", "plugins/rest/http_port:8000"]

  event_log:
    <<: *service
    command: ["python", "-m", "event_log"]

  llm_steer:
    <<: *service
    depends_on: [router, event_log]
    command: ["python", "-m", "services.llm_steer"]

  sim:
    <<: *service
    depends_on: [router, event_log]
    command: ["python", "-m", "services.sim"]

  calibrator:
    <<: *service
    depends_on: [router, event_log, llm_steer]
    command: ["python", "-m", "services.calibrator"]

  planner:
    <<: *service
    depends_on: [router, event_log, llm_steer, sim]
    command: ["python", "-m", "services.planner"]

  # The CLI, for `docker compose run --rm cli <verb> ...`
  cli:
    <<: *service
    restart: "no"
    profiles: [cli]
    entrypoint: ["steerposer"]
    command: ["status"]

volumes:
  steerposer-data:
