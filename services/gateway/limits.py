"""The web gateway's limits in one place (no imports: `opal --help` reads the defaults)."""

MAX_SESSIONS = 1000  # sessions open at once (--max-sessions): the oldest finished make room, then "busy"
MAX_CONNECTIONS = 200  # HTTP connections open at once (--max-connections): one more gets a 503
UNANSWERED_TIMEOUT = 600.0  # seconds: a session whose page was never answered ends sooner than --session-timeout
HEADER_TIMEOUT = 10.0  # seconds to send a request's head (request line and headers)
KEEP_ALIVE_TIMEOUT = 5  # seconds an idle connection stays open between requests
BODY_TIMEOUT = 10.0  # seconds to send a request's body
MAX_BODY = 16_384  # bytes of a request's body, chunked or not
MAX_TEXT = 300  # characters of a description, a command or a comment
