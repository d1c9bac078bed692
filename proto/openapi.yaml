openapi: 3.1.0
info:
  title: hairbake bake service
  version: 0.1.0
  description: >
    Queues bakes of the occlusion attributes (N_O, h_O) of a hair scene and serves frames shaded
    from them. Every error is an RFC 9457 problem document (application/problem+json).
    Besides the statuses listed per route, any request may get 421 (a server without a token
    answers only Host names of loopback: localhost, *.localhost, loopback addresses), 414 (a URI
    over 8192 bytes), 405 with Allow (a method the route does not take), 408 (a body
    slower than `serve --body-timeout`), and a connection over `serve --max-connections` gets 503
    with Retry-After before its request is read.
paths:
  /healthz:
    get:
      summary: Liveness.
      responses:
        "200": {description: The process answers.}
  /readyz:
    get:
      summary: Readiness (the database answers).
      responses:
        "200": {description: Ready.}
        "503": {description: "Not ready: the database does not answer, or the store cannot take a write (a full disk); ready again by itself once it can (problem document)."}
  /metrics:
    get:
      summary: Prometheus counters (bakes by state, queue depth, bake and frame durations, frame cache hits and misses, bytes stored).
      responses:
        "200": {description: "text/plain; version=0.0.4"}
  /openapi.yaml:
    get:
      summary: This document.
      responses:
        "200": {description: The OpenAPI document, application/yaml.}
  /:
    get:
      summary: The web viewer (HTML; its script and style at /viewer.js and /viewer.css, embedded in the binary).
      responses:
        "200": {description: "text/html, with a Content-Security-Policy allowing this origin only."}
  /viewer.js:
    get:
      summary: The viewer's script.
      responses:
        "200": {description: text/javascript}
  /viewer.css:
    get:
      summary: The viewer's style.
      responses:
        "200": {description: text/css}
  /scene.schema.json:
    get:
      summary: The JSON Schema of scene files (proto/scene.schema.json), which the viewer checks a scene against before sending it.
      responses:
        "200": {description: application/schema+json}
  /v1/bakes:
    get:
      summary: Bakes newest first (by first submission, then id), all or of one state, a page at a time.
      parameters:
        - {name: limit, in: query, schema: {type: integer, minimum: 1, maximum: 100, default: 20}}
        - {name: after, in: query, schema: {type: string}, description: "The previous page's `next`: a cursor `<created>.<id>` naming where that page ended, which holds even if that bake has since been collected. A bake id is also accepted (400 if there is no such bake)."}
        - {name: state, in: query, schema: {type: string, enum: [queued, running, succeeded, failed, canceled]}}
      responses:
        "200": {description: "{\"bakes\": [Bake], \"next\": cursor | null}"}
        "400": {$ref: "#/components/responses/Problem"}
    post:
      summary: Queue a bake. The id is a content hash of the normalised request, so an identical request returns the same bake.
      parameters:
        - {name: Idempotency-Key, in: header, required: false, schema: {type: string, maxLength: 255}, description: "Binds to the first request made with it; a different request with the same key is refused (422)."}
      requestBody:
        required: true
        content:
          application/json:
            schema: {$ref: "#/components/schemas/BakeRequest"}
      responses:
        "200": {description: That exact bake is already done., content: {application/json: {schema: {$ref: "#/components/schemas/Bake"}}}}
        "202": {description: Accepted; Location names the bake., content: {application/json: {schema: {$ref: "#/components/schemas/Bake"}}}}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "415": {description: "The body is not application/json (problem document, with Accept-Post)."}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "507": {description: "The server's disk is full; nothing was recorded (problem document, with Retry-After)."}
  /v1/bakes/{id}:
    parameters:
      - {name: id, in: path, required: true, schema: {type: string, pattern: "^[0-9a-f]{64}$"}}
    get:
      summary: State and progress of a bake.
      responses:
        "200": {description: The bake., content: {application/json: {schema: {$ref: "#/components/schemas/Bake"}}}}
        "404": {$ref: "#/components/responses/Problem"}
    delete:
      summary: Cancel a queued or running bake (again on a canceled one); a bake that already succeeded or failed stays as it is.
      responses:
        "202": {description: Cancellation requested., content: {application/json: {schema: {$ref: "#/components/schemas/Bake"}}}}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /v1/bakes/{id}/events:
    parameters:
      - {name: id, in: path, required: true, schema: {type: string}}
    get:
      summary: Progress as Server-Sent Events (event "progress", data a Bake), ending with the final state.
      responses:
        "200": {description: text/event-stream}
        "404": {$ref: "#/components/responses/Problem"}
        "503": {description: "Too many open event streams (problem document, with Retry-After); poll GET /v1/bakes/{id} instead."}
  /v1/bakes/{id}/frames/{n}:
    parameters:
      - {name: id, in: path, required: true, schema: {type: string}}
      - {name: n, in: path, required: true, schema: {type: integer, minimum: 0}}
      - {name: format, in: query, schema: {type: string, enum: [png, exr], default: png}}
      - {name: width, in: query, schema: {type: integer, minimum: 1, maximum: 4096}}
      - {name: height, in: query, schema: {type: integer, minimum: 1, maximum: 4096}}
    get:
      summary: A frame shaded from the stored bake (N_O rotated with the skin for animated scenes, no ray tracing), cached.
      responses:
        "200": {description: "image/png (sRGB preview) or image/x-exr (linear RGBA); with ETag, and Server-Timing: for a render session (planning and loading the bake; near 0 when warm), pose, shadows, shade, raster, encode and total in ms; for a cached frame cache;desc=memory or cache;desc=stored;dur=(read)."}
        "304": {description: Not modified (If-None-Match matched the ETag).}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {description: "With a token configured, a frame that is not cached needs it to be rendered (cached frames are open)."}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /v1/bakes/{id}/plan:
    parameters:
      - {name: id, in: path, required: true, schema: {type: string}}
    get:
      summary: The whole plan the bake's frames are shaded with (the occlusion half it was baked with, and the environment half, lights, specular, prefilter and K), from the session that serves its frames.
      responses:
        "200": {description: "{\"choices\": [{effect, decision, reason, cost_seconds, tolerance}], \"cached\": bool (the environment half from the plan cache), \"seconds\": planning time, \"estimated_error\", \"target_error\"}"}
        "401": {description: "With a token configured, planning a bake whose frames are not being served needs it."}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "503": {description: "The store is out of reach for now (problem document, with Retry-After)."}
  /v1/bakes/{id}/ladder:
    parameters:
      - {name: id, in: path, required: true, schema: {type: string}}
    get:
      summary: The accuracy ladder of the bake's scene with these settings, its state and progress, and its result once it has run (one whose result was lost is queued again, and answered as queued).
      parameters:
        - {name: truth_samples, in: query, schema: {type: integer, minimum: 8, maximum: 1024, default: 64}}
        - {name: quick, in: query, schema: {type: boolean, default: false}}
      responses:
        "200": {description: "A Bake (kind ladder) with, once succeeded, result {of, truth_samples, quick, reference_seconds, reference_noise, hair_pixels, skin_pixels, rungs: [{name, method, parameters, seconds, frame_seconds, speed_up, front, rmse, mean, psnr_db, worst_1pct, skin_mean}]}.", content: {application/json: {schema: {$ref: "#/components/schemas/Bake"}}}}
        "400": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
    post:
      summary: Queues the accuracy ladder of a succeeded bake's scene like a bake (its own record, progress, events and DELETE under the id answered; identical requests share it). The body may be empty (the defaults) but is sent as application/json.
      requestBody:
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                truth_samples: {type: integer, minimum: 8, maximum: 1024, default: 64, description: "Reference samples per point; with the bake's image, at most 50,331,648 pixel samples (1024x768 at 64): a 400 names the most a larger frame may ask for."}
                quick: {type: boolean, default: false, description: "The short ladder: a look, not a measurement."}
      responses:
        "200": {description: Already run; the ladder with its result., content: {application/json: {schema: {$ref: "#/components/schemas/Bake"}}}}
        "202": {description: Accepted; Location names the ladder's record (/v1/bakes/{ladder id})., content: {application/json: {schema: {$ref: "#/components/schemas/Bake"}}}}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "415": {description: "The body is not application/json (problem document, with Accept-Post)."}
        "429": {$ref: "#/components/responses/Problem"}
        "507": {description: "The server's disk is full; nothing was recorded (problem document, with Retry-After)."}
  /v1/jobs:
    get:
      summary: Jobs in the order they were accepted, a page at a time, of one state or all.
      parameters:
        - {name: limit, in: query, schema: {type: integer, minimum: 1, maximum: 100, default: 20}}
        - {name: after, in: query, schema: {type: string}, description: The last job id of the previous page (its `next`).}
        - {name: state, in: query, schema: {type: string, enum: [queued, running, succeeded, failed]}, description: "Only jobs in this state. A job's state comes from its frames, so a filtered page looks at up to 1,000 jobs and may hold fewer than limit with a next to go on from."}
      responses:
        "200": {description: "{\"jobs\": [{id, bake, state, priority}], \"next\": id | null}"}
        "400": {$ref: "#/components/responses/Problem"}
    post:
      summary: A render-farm job, one bake (queued if needed) and a frame range rendered from it as it finishes, highest priority first.
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              required: [bake, first, last]
              properties:
                bake: {$ref: "#/components/schemas/BakeRequest"}
                first: {type: integer, minimum: 0}
                last: {type: integer, minimum: 0}
                priority: {type: integer, default: 0}
                format: {type: string, enum: [png, exr], default: png}
                width: {type: integer, minimum: 1, maximum: 4096}
                height: {type: integer, minimum: 1, maximum: 4096}
      responses:
        "202": {description: Accepted; Location names the job., content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "415": {description: "The body is not application/json (problem document, with Accept-Post)."}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
        "507": {description: "The server's disk is full; nothing was recorded (problem document, with Retry-After)."}
  /v1/jobs/{id}:
    parameters:
      - {name: id, in: path, required: true, schema: {type: string}}
    get:
      summary: A job and the state of each of its frames.
      responses:
        "200": {description: The job., content: {application/json: {schema: {$ref: "#/components/schemas/Job"}}}}
        "404": {$ref: "#/components/responses/Problem"}
security:
  - {}
  - bearer: []
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: Required for POST and DELETE when the server has a token (always beyond loopback).
  responses:
    Problem:
      description: An RFC 9457 problem document.
      content:
        application/problem+json:
          schema:
            type: object
            properties:
              type: {type: string}
              title: {type: string}
              status: {type: integer}
              detail: {type: string}
  schemas:
    BakeRequest:
      type: object
      additionalProperties: false
      required: [scene]
      properties:
        scene:
          description: A built-in scene name ("furry-torus") or a scene object (proto/scene.schema.json). File references are accepted only when the server runs with --files DIR and must resolve inside DIR (no "..", no absolute path or symlink leading out); the files' content hashes are part of the bake id.
          oneOf: [{type: string}, {type: object}]
        strands: {type: integer, minimum: 0, description: Overrides the strand count of the built-in groom.}
        rays: {type: integer, minimum: 1, maximum: 4096, default: 64}
        source: {type: string, enum: [auto, skin, raytrace], default: auto}
    Job:
      type: object
      properties:
        id: {type: string}
        bake: {type: string}
        bake_state: {type: string}
        state: {type: string, enum: [queued, running, succeeded, failed]}
        priority: {type: integer}
        frames:
          type: array
          items:
            type: object
            properties:
              frame: {type: integer}
              state: {type: string, enum: [pending, running, done, failed]}
              error: {type: [string, "null"]}
              url: {type: string, description: Where the rendered frame is served (from the cache).}
    Bake:
      type: object
      properties:
        id: {type: string}
        state: {type: string, enum: [queued, running, succeeded, failed, canceled]}
        progress: {type: number, minimum: 0, maximum: 1}
        error: {type: [string, "null"]}
        seconds: {type: [number, "null"]}
        plan:
          type: [array, "null"]
          description: The occlusion plan the bake followed (source and inner sphere), once it ran; each item {effect, decision, reason, cost_seconds, tolerance}.
          items: {type: object}
        frames: {type: integer, minimum: 0, description: "The frames of its shot (0 to frames - 1 at /frames/{n}); 0 for a ladder."}
        kind: {type: string, enum: [bake, ladder], description: "A bake, or an accuracy ladder of one (queued like a bake; its result at `ladder`)."}
        ladder: {type: string, description: "For a ladder: the route of its result."}
