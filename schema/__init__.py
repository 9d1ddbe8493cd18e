"""The wire contract between the robots: versioned pydantic messages in one msgpack codec."""
