"""The gRPC ingest tier: validation, authentication, durable writes, and the agent client."""
