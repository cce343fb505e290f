# odisi_node: client of the Luna ODiSI 6000 streaming protocol.
# Topics: strain (PointCloud2, strain contract; ch<N>/strain for several channels),
# tare (latched), ~/metadata and ~/state (latched), ~/raw (optional), /diagnostics.
odisi_node:
  ros__parameters:
    host: 127.0.0.1              # ODiSI control PC (Settings -> Streaming Properties)
    port: 50000
    channels: [1]                # one strain topic per channel
    frame_id: ctsdr_fiber        # _ch<N> appended when several channels are configured
    checksum_mode: count         # off | count | drop  (the CRC variant is unconfirmed)
    checksum_variant: arc        # arc | umts | modbus  (CRC-16 over poly 0x8005)
    checksum_coverage: json_crlf # json | json_crlf
    not_measuring_policy: hold   # publish | drop | hold (View-mode data is never released)
    hold_s: 6.0                  # > the ~5 s metadata period
    hold_max_frames: 400
    hold_max_bytes: 100663296    # 96 MiB of held strain + quality (16 B per gauge)
    max_buffer_bytes: 4194304    # framer bound; a few times the largest legal message
    honor_time_zone: false       # the guide says measurement times are UTC
    publish_raw: false           # exact frames on ~/raw for later re-parse
    strain_qos_depth: 500        # reliable keep-last: 16 s at 31.25 Hz, 0.5 s at 1000 Hz
    connect_timeout_s: 1.0
    reconnect_max_s: 1.0         # backoff cap: back within ~1 s of the instrument
    stale_timeout_s: 0.0         # 0: a stopped instrument may stay silent
    diagnostics_period_s: 1.0
