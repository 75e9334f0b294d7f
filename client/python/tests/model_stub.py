"""A scripted OpenAI-compatible model for the Python tests: per episode (the request's `user`),
the planner navigates front twice and then stops; the grounder points at the lower middle."""
import json
import sys
from collections import defaultdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

CALLS = defaultdict(int)


class Handler(BaseHTTPRequestHandler):
    def log_message(self, *args):
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["content-length"])))
        stage = body.get("response_format", {}).get("json_schema", {}).get("name", "")
        key = (stage, body.get("user", ""))
        n = CALLS[key]
        CALLS[key] += 1
        if stage == "vision_action":
            content = {"bbox_2d": [450, 500, 550, 800], "description": "floor ahead", "decision": "NAVIGATE"}
        elif n < 2:
            content = {"progress": "", "reasoning": "", "action": "navigate", "direction": "front"}
        else:
            content = {"progress": "done", "reasoning": "", "action": "stop"}
        out = json.dumps({
            "choices": [{"message": {"role": "assistant", "content": json.dumps(content)}}],
            "usage": {"prompt_tokens": 100, "completion_tokens": 10},
        }).encode()
        self.send_response(200)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)


if __name__ == "__main__":
    ThreadingHTTPServer(("127.0.0.1", int(sys.argv[1])), Handler).serve_forever()
