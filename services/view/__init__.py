"""The Foxglove view of a lab (issue 13): covfleet messages as Foxglove well-known messages
(scene.py, pure), their encoding (codec.py), the live WebSocket server (server.py), the
recorder's derived channels and self-describing recordings (record.py, labinfo.py), and the
run report (report.py)."""
