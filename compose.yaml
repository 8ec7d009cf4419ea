# freezeframe: a whole simulated rig in containers, from one image (the Dockerfile beside this file).
#
#   docker compose up --build           # host + 4 simulated cameras + workers + renderer
#   docker compose run --rm shoot       # take a shot (prints the shot folder)
#   docker compose up --scale texture=2 # more texture workers (each takes its id from its container)
#
# The data folder is the named volume `ffdata`, mounted at /data in every server-side service
# (`--data /data`): shots land in /data/shots/<shot>/, with bullet_time.mp4 at the end. The host
# publishes the Zenoh router on port 7447, so real cameras on the LAN can join the same rig:
# `freezeframe camera --connect tcp/<docker-host-ip>:7447 --source opencv:0` (docs/lan.md).
# Rerun: the server-side nodes save one .rrd each under /data/rerun/, all with the recording id
# freezeframe-compose, so `rerun /data/rerun/*.rrd` shows them as one recording; to watch live,
# replace `save ...` with `connect rerun+http://<viewer-ip>:9876/proxy`.
#
# Each service lists the keys (under ff/rig/) it publishes and subscribes, dora-dataflow style.

x-freezeframe: &freezeframe
  build: .
  image: freezeframe:local
  restart: unless-stopped
  environment:
    FREEZEFRAME_RIG: rig
    FREEZEFRAME_RECORDING_ID: freezeframe-compose

x-server: &server
  <<: *freezeframe
  volumes:
    - ffdata:/data
  depends_on:
    - host

services:
  # host: Zenoh router (in-process), clock server, trigger, shot store.
  #   publishes: cmd/shoot, shot/<s>/ack/<cam>, shot/<s>/ready, work/texture/<worker>, shot/<s>/status
  #   subscribes: cmd/shoot-request, shot/*/frame/*, shot/*/texture/*, sync/*, preview/*, shot/*/status
  #   answers: clock, store/**; watches: alive/**
  host:
    <<: *freezeframe
    command: [host, --listen, tcp/0.0.0.0:7447, --data, /data, --sim-truth,
              --rerun, save, /data/rerun/host.rrd]
    ports:
      - "7447:7447"
    volumes:
      - ffdata:/data

  # cam0..cam3: simulated cameras on a 4-camera arc (ids cam00..cam03 from the simulator).
  #   publishes: sync/<cam>, shot/<s>/frame/<cam>, preview/<cam>; queries: clock
  #   subscribes: cmd/shoot, shot/*/ack/<cam>
  cam0:
    <<: *freezeframe
    command: [camera, --connect, tcp/host:7447, --source, sim, --sim-index, "0", --sim-cameras, "4",
              --preview-s, "2"]
    depends_on: [host]
  cam1:
    <<: *freezeframe
    command: [camera, --connect, tcp/host:7447, --source, sim, --sim-index, "1", --sim-cameras, "4",
              --preview-s, "2"]
    depends_on: [host]
  cam2:
    <<: *freezeframe
    command: [camera, --connect, tcp/host:7447, --source, sim, --sim-index, "2", --sim-cameras, "4",
              --preview-s, "2"]
    depends_on: [host]
  cam3:
    <<: *freezeframe
    command: [camera, --connect, tcp/host:7447, --source, sim, --sim-index, "3", --sim-cameras, "4",
              --preview-s, "2"]
    depends_on: [host]

  # geometry: structure from motion (or the shot's calibration), k-means, cylinder and plane.
  #   subscribes: shot/*/ready; queries: store/<s>/** (frames it lacks)
  #   publishes: shot/<s>/geometry, shot/<s>/status
  geometry:
    <<: *server
    command: [geometry, --connect, tcp/host:7447, --data, /data, --id, geometry,
              --rerun, save, /data/rerun/geometry.rrd]

  # texture: segmentation, foreground and background textures, inpainting. The segmenter follows
  # the simulated subject (as the demo's): these cameras show the cylinder (their default: the
  # image carries no CesiumMan.glb, which is never copied into the project), no person, so GrabCut
  # seeded by the geometry; cameras with `--sim-subject person` (the shared data folder mounted
  # beside the project, sim.person.PERSON_GLB) take `--segmenter selfie` (the model is in the image).
  # No --id: scaled replicas stay distinct.
  #   subscribes: work/texture/<worker>, shot/*/geometry; queries: store/<s>/**
  #   publishes: shot/<s>/texture/<cam>, shot/<s>/status; declares: alive/texture/<worker>
  texture:
    <<: *server
    command: [texture, --connect, tcp/host:7447, --data, /data, --segmenter, geometry]

  # renderer: virtual camera path, two-pass rendering, /data/shots/<s>/bullet_time.mp4.
  #   subscribes: shot/*/ready, shot/*/geometry, shot/*/texture/*
  #   publishes: shot/<s>/result, shot/<s>/status
  renderer:
    <<: *server
    command: [renderer, --connect, tcp/host:7447, --data, /data, --id, renderer,
              --rerun, save, /data/rerun/renderer.rrd]

  # shoot: a one-off tool (`docker compose run --rm shoot`), not started by `up`.
  #   publishes: cmd/shoot-request; subscribes: cmd/shoot, shot/*/ready, shot/*/result, sync/*
  shoot:
    <<: *server
    restart: "no"
    profiles: [tools]
    command: [shoot, --connect, tcp/host:7447, --data, /data, --wait-cameras, "4", --timeout-s, "120"]

volumes:
  ffdata:
