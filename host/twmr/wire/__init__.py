"""The CAN wire: E2E protection, the DBC codecs (twmr and ODrive CANSimple), identity, transports, the fault layer."""
