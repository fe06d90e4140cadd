"""Where requests' bytes and results live: streamed uploads, the local result store and the S3-compatible one."""
