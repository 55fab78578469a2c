"""telestitch's live service (asyncio): cameras, stitching worker, WebRTC, control, REST."""
