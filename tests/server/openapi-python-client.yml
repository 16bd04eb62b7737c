# The configuration a client generated with openapi-python-client needs (docs/server.md, "A
# generated client"); tests/server/test_generated_client.py generates with it.
# openapi-python-client reads only JSON, text and application/octet-stream bodies: the two zip
# downloads (application/zip, a binary schema) are read as bytes (a File) with this.
content_type_overrides:
  application/zip: application/octet-stream
