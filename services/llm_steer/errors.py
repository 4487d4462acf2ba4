"""The one error type of llm_steer's core: a code (stable, for programs) and a message
(for people). The service turns it into a clean error reply; the CLI into a CliError."""


class LlmError(ValueError):
    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message
