# can_alert: NLOS_ALERT / NLOS_STATUS on the CAN bus (vehicle_nlos/can/vehicle_nlos.dbc is the contract;
# the cycle times, 100 ms and 200 ms, come from its GenMsgCycleTime attributes).
can_alert:
  ros__parameters:
    interface: virtual        # replay default; the vehicle launch file sets socketcan. '' = python-can config
    channel: ""               # e.g. can0; '' = python-can config (CAN_CHANNEL, can.rc) or interface default
    bitrate: 0                # bit/s; 0 = python-can config (CAN_BITRATE, can.rc) or the interface's default;
                              # ignored by virtual and socketcan (set with `ip link`)
    can_log: ""               # candump -L log of every frame sent, stamped with its camera frame's drive time in replay
    detection_timeout_s: 0.2  # no detection for this long (or 2.5 frame spacings, if longer) -> UNAVAILABLE + FAULT_NO_FRAMES
    fault_hold_s: 0.5         # after a send failure: FAULT_CAN_SEND for this long (UNAVAILABLE instead of CLEAR)
    send_timeout_s: 0.005     # longest a send may block on a full transmit buffer
    nominal_rate_hz: 0.0      # FAULT_RATE_LOW (status only; alerts keep their level) while the frame rate over
    rate_low_fraction: 0.7    # 1 s is below 0.7 x this (0 = the highest rate measured over a full second)
